"""tracking-dssm live, chosen per device: the first 18 s of a lab session the calibration no
longer fits, replayed in lockstep to two devices, one running tracking-dssm and one
aligned-dssm (each by its own model file). On the first the oracle's class-mean tracker moves
the learners' means (a ``class_means_tracked`` event per update, engaging and releasing) and
inference runs the moved means from the next tick, oracle updates on the same tick included;
the second never tracks. Both give exactly the offline evaluator's motor commands."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from orthosis.algorithm.algorithm_config import AlgorithmConfig, OracleSettings
from orthosis.algorithm.class_tracking import MeanUpdate
from orthosis.algorithm.methods import train
from orthosis.datasets.roam_csv import load_roam_csv
from orthosis.model.model_file import Method, Model, model_from_dict, save_model
from orthosis.recording import Recording
from orthosis.studies.evaluation import run_model_aligned, run_tracked, select_model_columns
from orthosis.wire import keys
from orthosis.wire.messages import Event, IntentMessage, ModelAnnouncement, MotorCommandMessage
from tests.integration.conftest import Collect, Collector, StartService
from tests.real_data import lab_csv, truncated_copy

TRACKED, ALIGNED = "lab1", "lab2"
METHOD_OF: dict[str, Method] = {TRACKED: "tracking-dssm", ALIGNED: "aligned-dssm"}
# Offline on jx_01 calibrated on jx_02_short, the tracker engages at tick 949, lets go at
# 1249 and engages again from 1549; the smaller pool makes the oracle update too, once on
# the same tick as a mean update (999), which tests the order the two apply in.
TICKS = 1800
ALGORITHM = AlgorithmConfig(oracle=OracleSettings(pool_size=100, unconfident_entropy=0.5))
TIMEOUT_S = 240.0


def live_commands(collector: Collector[Any]) -> np.ndarray:
    live: dict[int, int] = {}
    for message in [*collector.seen, *collector.drain()]:
        if message.source == "classifier":
            live.setdefault(message.seq, int(message.command))
    assert sorted(live) == list(range(TICKS))
    return np.array([live[tick] for tick in range(TICKS)], dtype=np.int8)


def offline_mean_updates(model: Model, recording: Recording) -> tuple[MeanUpdate, ...]:
    """The class-mean updates the per-sample engine makes (``run_model_aligned`` runs the same
    engine but tells only the re-alignments)."""
    features = model.standardiser.transform(select_model_columns(model, recording).features)
    return run_tracked(model, features, model.document.algorithm)[2]


def tracked_events(collector: Collector[Event]) -> list[Event]:
    return [e for e in [*collector.seen, *collector.drain()] if e.kind == "class_means_tracked"]


@pytest.mark.data
def test_live_services_track_the_class_means_on_the_device_that_runs_it(
    tmp_path: Path,
    start_service: StartService,
    collect: Collect,
) -> None:
    calibration = load_roam_csv(lab_csv("jx_02_short.csv"))
    recording_path = truncated_copy(lab_csv("jx_01.csv"), tmp_path / "jx_01_head.csv", TICKS)
    recording = load_roam_csv(recording_path)
    models, paths, offline = {}, {}, {}
    for device, method in METHOD_OF.items():
        models[device] = train(method, calibration, seed=0, algorithm=ALGORITHM)
        paths[device] = tmp_path / f"{device}.json"
        save_model(models[device], paths[device])
        offline[device] = run_model_aligned(models[device], recording)
    updates = offline_mean_updates(models[TRACKED], recording)
    result = offline[TRACKED][0]
    assert {u.engaged for u in updates} == {True, False}, "the stretch must engage and let go"
    assert {u.tick for u in updates} & set(result.update_ticks), "an oracle update must coincide"
    assert offline[TRACKED][1] == offline[ALIGNED][1] == (), "no re-alignment on this session"

    devices = list(METHOD_OF)
    commands = {d: collect(keys.motor_command(d), MotorCommandMessage) for d in devices}
    intents = collect(keys.intent(TRACKED), IntentMessage)
    events = {d: collect(keys.events(d), Event) for d in devices}
    announced = collect(keys.model(TRACKED), ModelAnnouncement)
    device_args = [arg for d in devices for arg in ("--device", d)]
    per_device = [f"--device-model={d}={paths[d]}" for d in devices]
    start_service("motor_bridge", "motor_bridge", devices, *device_args, "--model-version", "0")
    start_service("oracle", "oracle", devices, *device_args, *per_device)
    start_service("inference", "inference", devices, *device_args, *per_device, "--lockstep")
    # Both models share the calibration's standardisation, so one file serves the standardiser.
    start_service(
        "standardiser", "standardiser", devices, *device_args, "--model", str(paths[ALIGNED])
    )
    start_service(
        "gateway", "gateway", devices, *device_args, "--source", "csv",
        "--recording", str(recording_path), "--pacing", "lockstep", "--linger",
    )  # fmt: skip

    for device in devices:
        commands[device].expect(
            lambda m: m.seq == TICKS - 1 and m.source == "classifier",
            what=f"{device}: the classifier command of tick {TICKS - 1}",
            timeout_s=TIMEOUT_S,
        )
        mismatches = np.flatnonzero(live_commands(commands[device]) != offline[device][0].commands)
        assert mismatches.size == 0, f"{device}: live and offline differ at {mismatches[:20]}"
    # The moved means change the intents (here the commands they hold happen to agree), so
    # the intents prove that each mean update applied from the tick it does offline.
    seen = {m.seq: m for m in [*intents.seen, *intents.drain()]}
    np.testing.assert_array_equal([int(seen[t].intent) for t in range(TICKS)], result.intents)
    assert np.any(result.intents != offline[ALIGNED][0].intents)

    # The oracle tells of the last tick's update after inference has run that tick.
    events[TRACKED].expect(
        lambda e: e.kind == "class_means_tracked" and e.details["tick"] == updates[-1].tick,
        what=f"the class_means_tracked event of tick {updates[-1].tick}",
        timeout_s=TIMEOUT_S,
    )
    told = tracked_events(events[TRACKED])
    assert [e.details["tick"] for e in told] == [u.tick for u in updates]
    for event, update in zip(told, updates, strict=True):
        assert event.service == "oracle"
        assert event.details["engaged"] == update.engaged
        assert event.details["fit_gain_nats"] == pytest.approx(update.fit_gain_nats)
        largest = float(np.max(np.abs(update.offset)))
        assert event.details["largest_offset_sd"] == pytest.approx(largest)
        released = "back to the calibration's class means" in event.text
        assert released == (not update.engaged), event.text
    assert not tracked_events(events[ALIGNED])

    # The announced model (what a snapshot saves) carries the tracker's state and its offset.
    latest = max([*announced.seen, *announced.drain()], key=lambda a: a.model_version)
    snapshot = model_from_dict(latest.model)
    tracking = snapshot.document.tracking
    assert tracking is not None
    assert tracking.offset is not None
    assert tracking.updates == len(updates)
    np.testing.assert_allclose(tracking.offset, updates[-1].offset)
    for served, final in zip(
        snapshot.ensemble.learners, result.final_ensemble.learners, strict=True
    ):
        np.testing.assert_allclose(served.means, final.means)
    # One model version per tick that tracked the means or updated the learners (or both).
    assert snapshot.version == len({u.tick for u in updates} | set(result.update_ticks))
