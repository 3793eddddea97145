"""aligned-dssm live: a lab recording with the armband rotated, replayed in lockstep through
the pipeline services, makes the oracle re-align (an ``armband_realigned`` event with the
estimated shift), inference turn the features from the next tick, and the motor commands
equal the offline evaluator's, re-alignment included."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from orthosis import keys
from orthosis.datasets.roam_csv import load_roam_csv
from orthosis.evaluation import run_model_aligned
from orthosis.messages import Event, IntentMessage, ModelAnnouncement, MotorCommandMessage
from orthosis.methods import train
from orthosis.model_file import model_from_dict, save_model

from .conftest import Collector, StartService
from .test_pipeline_lockstep import LAB, truncated_copy

DEVICE = "lab1"
TICKS = 1500  # the default detector re-aligns jx_30 after about 7 s (offline, tick 699)


@pytest.mark.data
def test_live_services_realign_a_rotated_armband(
    tmp_path: Path,
    start_service: StartService,
    collect: Callable[..., Collector[Any]],
) -> None:
    if not (LAB / "jx_30.csv").is_file():
        pytest.skip(f"real data not present: {LAB}")
    model = train("aligned-dssm", load_roam_csv(LAB / "jx_02_short.csv"), seed=0)
    model_path = tmp_path / "model.json"
    save_model(model, model_path)
    recording_path = truncated_copy(LAB / "jx_30.csv", tmp_path / "jx_30_head.csv", TICKS)
    offline, realignments = run_model_aligned(model, load_roam_csv(recording_path))
    assert realignments, "the replayed stretch must make the detector re-align"

    commands = collect(keys.motor_command(DEVICE), MotorCommandMessage)
    intents = collect(keys.intent(DEVICE), IntentMessage)
    events = collect(keys.events(DEVICE), Event)
    models = collect(keys.model(DEVICE), ModelAnnouncement)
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

    first = realignments[0]
    event = events.expect(
        lambda e: e.kind == "armband_realigned", what="an armband_realigned event", timeout_s=240.0
    )
    assert event.service == "oracle"
    assert event.details["tick"] == first.tick
    assert event.details["previous_shift"] == first.previous_shift == 0
    assert event.details["shift"] == first.shift != 0
    assert event.details["evidence_nats"] == pytest.approx(first.evidence_nats)

    commands.expect(
        lambda m: m.seq == TICKS - 1 and m.source == "classifier",
        what=f"the classifier command of tick {TICKS - 1}",
        timeout_s=240.0,
    )
    live: dict[int, int] = {}
    for message in [*commands.seen, *commands.drain()]:
        if message.source == "classifier":
            live.setdefault(message.seq, int(message.command))
    assert sorted(live) == list(range(TICKS))
    live_commands = np.array([live[tick] for tick in range(TICKS)], dtype=np.int8)
    mismatches = np.flatnonzero(live_commands != offline.commands)
    assert mismatches.size == 0, f"live and offline differ at ticks {mismatches[:20].tolist()}"
    seen = {m.seq: m for m in [*intents.seen, *intents.drain()]}
    np.testing.assert_array_equal([int(seen[t].intent) for t in range(TICKS)], offline.intents)

    # The announced model (what a snapshot saves) carries the shift in force.
    announced = max([*models.seen, *models.drain()], key=lambda a: a.model_version)
    snapshot = model_from_dict(announced.model)
    assert snapshot.document.method == "aligned-dssm"
    assert snapshot.alignment_shift == realignments[-1].shift
    assert snapshot.document.alignment is not None
    assert snapshot.document.alignment.realignments == len(realignments)
    # One model version per tick that re-aligned or updated the learners (or both).
    changed_ticks = {event.tick for event in realignments} | set(offline.update_ticks)
    assert snapshot.version == len(changed_ticks)
