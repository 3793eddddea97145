"""Live = offline: a lab CSV replayed in lockstep through all five pipeline services gives
exactly the motor commands the offline evaluator computes for the same model and config."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from orthosis.algorithm.algorithm_config import AlgorithmConfig, OracleSettings
from orthosis.algorithm.methods import train
from orthosis.datasets.roam_csv import load_roam_csv
from orthosis.model.model_file import save_model
from orthosis.studies.evaluation import run_model
from orthosis.wire import keys
from orthosis.wire.messages import IntentMessage, MotorCommandMessage, OracleStatus

from .conftest import Collector, StartService

LAB = (
    Path(__file__).resolve().parents[2].parent / "shared" / "data" / "roam-orthosis" / "2022_12_14"
)
DEVICE = "lab1"
TICKS = 2500


def truncated_copy(source: Path, target: Path, rows: int) -> Path:
    """The header and the first ``rows`` data rows of a lab CSV (a test input in tmp_path)."""
    with source.open() as lines, target.open("w") as out:
        for index, line in enumerate(lines):
            if index > rows:
                break
            out.write(line)
    return target


@pytest.mark.data
def test_lockstep_replay_reproduces_the_offline_motor_commands(
    tmp_path: Path,
    start_service: StartService,
    collect: Callable[..., Collector[Any]],
) -> None:
    if not (LAB / "jx_00.csv").is_file():
        pytest.skip(f"real data not present: {LAB}")
    # A small pool and a lower "unconfident" bound make the oracle update many times within
    # the replayed stretch (16 times at seed 3), so the test also proves that updates take
    # effect at the same tick live as offline.
    algorithm = AlgorithmConfig(oracle=OracleSettings(pool_size=40, unconfident_entropy=0.5))
    model = train(
        "dssm-partial", load_roam_csv(LAB / "jx_02_short.csv"), seed=3, algorithm=algorithm
    )
    assert model.document.algorithm.adapt
    model_path = tmp_path / "model.json"
    save_model(model, model_path)
    recording_path = truncated_copy(LAB / "jx_00.csv", tmp_path / "jx_00_head.csv", TICKS)
    recording = load_roam_csv(recording_path)
    offline = run_model(model, recording)
    assert offline.oracle_updates >= 2, "the replayed stretch must exercise the oracle"

    commands = collect(keys.motor_command(DEVICE), MotorCommandMessage)
    intents = collect(keys.intent(DEVICE), IntentMessage)
    statuses = collect(keys.oracle_status(DEVICE), OracleStatus)
    device = ["--device", DEVICE]
    model_flag = ["--model", str(model_path)]
    start_service("motor_bridge", "motor_bridge", [DEVICE], *device, "--model-version", "0")
    start_service("oracle", "oracle", [DEVICE], *device, *model_flag)
    start_service("inference", "inference", [DEVICE], *device, *model_flag, "--lockstep")
    start_service("standardiser", "standardiser", [DEVICE], *device, *model_flag)
    start_service(
        "gateway", "gateway", [DEVICE], *device, "--source", "csv",
        "--recording", str(recording_path), "--pacing", "lockstep", "--linger",
    )  # fmt: skip

    last = commands.expect(
        lambda m: m.seq == TICKS - 1 and m.source == "classifier",
        what=f"the classifier command of tick {TICKS - 1}",
        timeout_s=240.0,
    )
    assert last.device == DEVICE
    live: dict[int, int] = {}
    for message in [*commands.seen, *commands.drain()]:
        if message.source == "classifier":
            live.setdefault(message.seq, int(message.command))
    assert sorted(live) == list(range(TICKS))
    live_commands = np.array([live[tick] for tick in range(TICKS)], dtype=np.int8)
    mismatches = np.flatnonzero(live_commands != offline.commands)
    assert mismatches.size == 0, f"live and offline differ at ticks {mismatches[:20].tolist()}"

    seen_intents = {m.seq: m for m in [*intents.seen, *intents.drain()]}
    assert sorted(seen_intents) == list(range(TICKS))
    np.testing.assert_array_equal(
        [int(seen_intents[t].intent) for t in range(TICKS)], offline.intents
    )
    final_status = max([*statuses.seen, *statuses.drain()], key=lambda s: s.seq)
    assert final_status.oracle_updates == offline.oracle_updates
    assert seen_intents[TICKS - 1].model_version == offline.oracle_updates
    print(json.dumps({"ticks": TICKS, "oracle_updates": offline.oracle_updates}))
