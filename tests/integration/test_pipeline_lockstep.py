"""Live = offline: a lab CSV replayed in lockstep through all five pipeline services gives
exactly the motor commands the offline evaluator computes for the same model and config."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from orthosis.datasets.roam_csv import load_roam_csv
from orthosis.model.model_file import save_model
from orthosis.studies.evaluation import run_model
from orthosis.wire import keys
from orthosis.wire.messages import IntentMessage, MotorCommandMessage, OracleStatus
from tests.integration.conftest import Collect, StartService
from tests.real_data import adaptive_lab_model, lab_csv, truncated_copy

DEVICE = "lab1"
TICKS = 2500


@pytest.mark.data
def test_lockstep_replay_reproduces_the_offline_motor_commands(
    tmp_path: Path,
    start_service: StartService,
    collect: Collect,
) -> None:
    source = lab_csv("jx_00.csv")
    model = adaptive_lab_model()
    assert model.document.algorithm.adapt
    model_path = tmp_path / "model.json"
    save_model(model, model_path)
    recording_path = truncated_copy(source, tmp_path / "jx_00_head.csv", TICKS)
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
