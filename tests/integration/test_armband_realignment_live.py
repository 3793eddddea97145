"""aligned-dssm live, chosen per device: the same rotated lab recording replayed in lockstep
to two devices, one running aligned-dssm and one DSSM-partial (each by its own model file).
On the first the oracle re-aligns (an ``armband_realigned`` event with the estimated shift)
and inference turns the features from the next tick; the second never re-aligns. Both give
exactly the offline evaluator's motor commands, re-alignment included."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from orthosis.algorithm.methods import train
from orthosis.datasets.roam_csv import load_roam_csv
from orthosis.model.model_file import Method, model_from_dict, save_model
from orthosis.studies.evaluation import run_model_aligned
from orthosis.wire import keys
from orthosis.wire.messages import Event, IntentMessage, ModelAnnouncement, MotorCommandMessage
from tests.integration.conftest import Collect, Collector, StartService
from tests.real_data import LAB, lab_csv, truncated_copy

ALIGNED, PAPER = "lab1", "lab2"
METHOD_OF: dict[str, Method] = {ALIGNED: "aligned-dssm", PAPER: "dssm-partial"}
TICKS = 1500  # the default detector re-aligns jx_30 after about 6.5 s (offline, tick 649)


def live_commands(collector: Collector[Any]) -> np.ndarray:
    live: dict[int, int] = {}
    for message in [*collector.seen, *collector.drain()]:
        if message.source == "classifier":
            live.setdefault(message.seq, int(message.command))
    assert sorted(live) == list(range(TICKS))
    return np.array([live[tick] for tick in range(TICKS)], dtype=np.int8)


@pytest.mark.data
def test_live_services_realign_a_rotated_armband_on_the_device_that_runs_it(
    tmp_path: Path,
    start_service: StartService,
    collect: Collect,
) -> None:
    source = lab_csv("jx_30.csv")
    calibration = load_roam_csv(LAB / "jx_02_short.csv")
    recording_path = truncated_copy(source, tmp_path / "jx_30_head.csv", TICKS)
    recording = load_roam_csv(recording_path)
    models, paths, offline = {}, {}, {}
    for device, method in METHOD_OF.items():
        models[device] = train(method, calibration, seed=0)
        paths[device] = tmp_path / f"{device}.json"
        save_model(models[device], paths[device])
        offline[device] = run_model_aligned(models[device], recording)
    result, realignments = offline[ALIGNED]
    assert realignments, "the replayed stretch must make the detector re-align"
    assert offline[PAPER][1] == ()

    devices = list(METHOD_OF)
    commands = {d: collect(keys.motor_command(d), MotorCommandMessage) for d in devices}
    intents = collect(keys.intent(ALIGNED), IntentMessage)
    events = {d: collect(keys.events(d), Event) for d in devices}
    announced = collect(keys.model(ALIGNED), ModelAnnouncement)
    device_args = [arg for d in devices for arg in ("--device", d)]
    per_device = [f"--device-model={d}={paths[d]}" for d in devices]
    start_service("motor_bridge", "motor_bridge", devices, *device_args, "--model-version", "0")
    start_service("oracle", "oracle", devices, *device_args, *per_device)
    start_service("inference", "inference", devices, *device_args, *per_device, "--lockstep")
    # Both models share the calibration's standardisation, so one file serves the standardiser.
    start_service(
        "standardiser", "standardiser", devices, *device_args, "--model", str(paths[PAPER])
    )
    start_service(
        "gateway", "gateway", devices, *device_args, "--source", "csv",
        "--recording", str(recording_path), "--pacing", "lockstep", "--linger",
    )  # fmt: skip

    first = realignments[0]
    event = events[ALIGNED].expect(
        lambda e: e.kind == "armband_realigned", what="an armband_realigned event", timeout_s=240.0
    )
    assert event.service == "oracle"
    assert event.details["tick"] == first.tick
    assert event.details["previous_shift"] == first.previous_shift == 0
    assert event.details["shift"] == first.shift != 0
    assert event.details["evidence_nats"] == pytest.approx(first.evidence_nats)

    for device in devices:
        commands[device].expect(
            lambda m: m.seq == TICKS - 1 and m.source == "classifier",
            what=f"{device}: the classifier command of tick {TICKS - 1}",
            timeout_s=240.0,
        )
        mismatches = np.flatnonzero(live_commands(commands[device]) != offline[device][0].commands)
        assert mismatches.size == 0, f"{device}: live and offline differ at {mismatches[:20]}"
    seen = {m.seq: m for m in [*intents.seen, *intents.drain()]}
    np.testing.assert_array_equal([int(seen[t].intent) for t in range(TICKS)], result.intents)
    # The turned session defeats the paper's method and not ours, on the same stream.
    assert np.mean(offline[ALIGNED][0].commands != offline[PAPER][0].commands) > 0.2
    paper_events = [*events[PAPER].seen, *events[PAPER].drain()]
    assert not [e for e in paper_events if e.kind == "armband_realigned"]

    # The announced model (what a snapshot saves) carries the shift in force.
    latest = max([*announced.seen, *announced.drain()], key=lambda a: a.model_version)
    snapshot = model_from_dict(latest.model)
    assert snapshot.document.method == "aligned-dssm"
    assert snapshot.alignment_shift == realignments[-1].shift
    assert snapshot.document.alignment is not None
    assert snapshot.document.alignment.realignments == len(realignments)
    # One model version per tick that re-aligned or updated the learners (or both).
    changed_ticks = {e.tick for e in realignments} | set(result.update_ticks)
    assert snapshot.version == len(changed_ticks)
