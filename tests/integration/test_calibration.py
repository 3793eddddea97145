"""Calibration end to end over the real services: the control plane runs the practice
protocol against the simulated subject that follows its cues, the motor bridge moves the
motor as the protocol says, the trained model is stored as a snapshot and adopted by
inference; cancel holds the motor and deploys nothing; bad requests get clear 4xx."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from orthosis.intents import Intent, MotorCommand
from orthosis.wire import keys
from orthosis.wire.keys import Modality
from orthosis.wire.messages import (
    Cue,
    Event,
    IntentMessage,
    LabelSample,
    MotorCommandMessage,
    MotorPositionSample,
)
from orthosis_services.control_plane.calibration import practice_protocol
from tests.integration.conftest import Collect, Collector, StartService
from tests.integration.control_plane_harness import (
    DEVICE,
    MONITOR_TOKEN,
    ControlPlaneProcess,
    StartControlPlane,
    start_pipeline,
)

CALIBRATION = f"/api/devices/{DEVICE}/calibration"
# The practice protocol takes ~12 s of wall time; training and deployment on two shared cores.
DONE_TIMEOUT_S = 120.0


def start_emulated_pipeline(start_service: StartService, model: Path, ports: Path) -> None:
    """The pipeline on the emulated orthosis's serial line: its subject hears the cues, the
    bridge drives its motor through the line, the gateway reads its sensors."""
    device, model_flag = ["--device", DEVICE], ["--model", str(model)]
    port = ["--port", str(ports / f"{DEVICE}.tty")]
    start_service("device_emulator", "device_emulator", [DEVICE], *device, "--port-dir",
                  str(ports))  # fmt: skip
    start_service("motor_bridge", "motor_bridge", [DEVICE], *device, "--model-version", "0",
                  "--motor", "serial", *port)  # fmt: skip
    for name in ("oracle", "inference", "standardiser"):
        start_service(name, name, [DEVICE], *device, *model_flag)
    start_service("gateway", "gateway", [DEVICE], *device, "--source", "serial", *port)


def start_cue_following_pipeline(start_service: StartService, model: Path) -> None:
    start_pipeline(start_service, model, with_gateway=False)
    start_service(
        "gateway", "gateway", [DEVICE], "--device", DEVICE, "--source", "simulated",
        "--follow-cues", "--pacing", "realtime",
    )  # fmt: skip


def wait_calibration(
    client: httpx.Client, done: Callable[[dict[str, Any]], bool], timeout_s: float
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        answer = client.get(CALIBRATION)
        assert answer.status_code == 200, answer.text
        status: dict[str, Any] = answer.json()
        if done(status):
            return status
        assert status["state"] not in ("failed", "cancelled"), f"calibration ended: {status!r}"
        assert time.monotonic() < deadline, f"calibration still {status}"
        time.sleep(0.2)  # polling the HTTP API with a deadline, not synchronisation


def wait_device_status(
    client: httpx.Client, done: Callable[[dict[str, Any]], bool], timeout_s: float
) -> dict[str, Any]:
    """Poll the device's status (one and the list) until ``done``; every answer must be 200."""
    deadline = time.monotonic() + timeout_s
    while True:
        listed = client.get("/api/devices")
        assert listed.status_code == 200, listed.text
        answer = client.get(f"/api/devices/{DEVICE}")
        assert answer.status_code == 200, answer.text
        status: dict[str, Any] = answer.json()
        if done(status):
            return status
        assert time.monotonic() < deadline, f"device status still {status}"
        time.sleep(0.1)  # polling the HTTP API with a deadline, not synchronisation


def cue_of_step(index: int) -> Callable[[Cue], bool]:
    return lambda cue: cue.step == index


def label_of_step(index: int) -> Callable[[LabelSample], bool]:
    return lambda label: label.seq == index


def wait_for_gateway(control_plane: ControlPlaneProcess) -> None:
    deadline = time.monotonic() + 30.0
    with control_plane.client() as client:
        while True:
            answer = client.get(f"/api/devices/{DEVICE}")
            present = set(answer.json()["services"]) if answer.status_code == 200 else set()
            if {"gateway", "motor_bridge", "inference"} <= present:
                return
            assert time.monotonic() < deadline, f"device never seen: {answer.text}"
            time.sleep(0.1)  # polling the HTTP API with a deadline, not synchronisation


@dataclass(frozen=True)
class Rig:
    """The cue-following pipeline and the control plane of one device, seen to be up; the
    collectors were declared before anything started, so that nothing they await is missed."""

    control_plane: ControlPlaneProcess
    cues: Collector[Cue]
    labels: Collector[LabelSample]
    commands: Collector[MotorCommandMessage]
    events: Collector[Event]
    intents: Collector[IntentMessage]
    encoder: Collector[MotorPositionSample]
    live_device: bool  # the emulated orthosis: its samples come as they come


@pytest.fixture
def rig(
    start_service: StartService,
    start_control_plane: StartControlPlane,
    model_path: Path,
    collect: Collect,
    request: pytest.FixtureRequest,
    tmp_path: Path,
) -> Rig:
    """``request.param`` (indirect): ``"simulated"`` (the gateway's cue-following subject,
    the default) or ``"emulated"`` (the emulated orthosis, closed loop)."""
    cues = collect(keys.cue(DEVICE), Cue)
    labels = collect(keys.label(DEVICE), LabelSample)
    commands = collect(keys.motor_command(DEVICE), MotorCommandMessage)
    events = collect(keys.events(DEVICE), Event)
    intents = collect(keys.intent(DEVICE), IntentMessage)
    encoder = collect(keys.sensor(DEVICE, Modality.MOTOR), MotorPositionSample)
    live_device = getattr(request, "param", "simulated") == "emulated"
    if live_device:
        start_emulated_pipeline(start_service, model_path, tmp_path / "ports")
    else:
        start_cue_following_pipeline(start_service, model_path)
    control_plane = start_control_plane()
    wait_for_gateway(control_plane)
    return Rig(control_plane, cues, labels, commands, events, intents, encoder, live_device)


@pytest.mark.parametrize("rig", ["simulated", "emulated"], indirect=True)
def test_calibration_trains_deploys_and_inference_adopts_the_model(rig: Rig) -> None:
    cues, labels, commands = rig.cues, rig.labels, rig.commands
    events, intents, control_plane = rig.events, rig.intents, rig.control_plane
    protocol = practice_protocol()
    with control_plane.client() as client:
        assert client.get(CALIBRATION).json()["state"] == "idle"
        started = client.post(CALIBRATION, json={"protocol": "practice"})
        assert started.status_code == 202, started.text
        assert started.json()["state"] == "running"
        assert started.json()["steps"] == len(protocol.steps)
        calibration_id = started.json()["calibration_id"]
        # The subject sees every cue, in order, with Table I's labels on the label topic.
        for index, step in enumerate(protocol.steps):
            cue = cues.expect(cue_of_step(index), what=f"cue {index}", timeout_s=30)
            assert (cue.text, cue.instruction) == (step.cue, step.instruction)
            assert cue.label == step.label
            assert cue.calibration_id == calibration_id
            label = labels.expect(label_of_step(index), what=f"label {index}")
            assert label.intent == step.label
            assert label.sensor_time_ns == cue.sensor_time_ns
        final = cues.expect(lambda c: c.final, what="the final cue", timeout_s=30)
        assert final.instruction == Intent.RELAX
        done = wait_calibration(client, lambda s: s["state"] == "done", DONE_TIMEOUT_S)
        assert done["progress"] == 1.0
        assert done["error"] is None
        version = done["model_version"]
        snapshot = client.get(f"/api/snapshots/{done['snapshot_id']}")
        assert snapshot.status_code == 200, snapshot.text
        assert snapshot.json()["model"]["method"] == "dssm-partial"
        ticks = snapshot.json()["model"]["training"]["ticks"]
        # A live device's samples are published as they come (lossy DATA_STREAM): on a busy
        # machine a run lost 12 % of the ticks; a paced simulated source loses fewer.
        kept = 0.8 if rig.live_device else 0.9
        assert kept * protocol.duration_s * 100 < ticks <= protocol.duration_s * 100
        audit = client.get("/api/audit", params={"device": DEVICE}).json()
        actions = [entry["action"] for entry in audit]
        assert "calibration_started" in actions
        assert "calibration_deployed" in actions
    # The motor moved as the protocol says: retract for open, extend for close.
    driven = [c.command for c in commands.drain() if c.source == "calibration"]
    assert MotorCommand.RETRACT_TENDON in driven
    assert driven[-1] == MotorCommand.EXTEND_TENDON
    # And the motor really went there (the simulated subject's scripted one, or the
    # emulated one through the serial line): retracted during the open steps.
    rig.encoder.drain()
    assert max(m.motor_position_counts for m in rig.encoder.seen) > 4_000
    events.expect(
        lambda e: e.service == "motor_bridge" and e.kind == "calibration_ended",
        what="the bridge ending calibration control",
    )
    # Inference switched to the new lineage with fresh state, and runs the deployed model.
    adopted = events.expect(
        lambda e: (
            e.service == "inference"
            and e.kind == "model_adopted"
            and e.details.get("model_version") == version
        ),
        what=f"inference adopting model {version}",
    )
    assert adopted.details["recalibration"] is True
    intents.expect(lambda m: m.model_version >= version, what=f"intents of model {version}",
                   timeout_s=30)  # fmt: skip


def test_cancel_holds_the_motor_and_deploys_nothing_and_bad_requests_are_4xx(rig: Rig) -> None:
    cues, events, control_plane = rig.cues, rig.events, rig.control_plane
    with control_plane.client() as client, control_plane.client(None) as anonymous:
        unknown = client.post("/api/devices/nobody/calibration", json={"protocol": "practice"})
        assert unknown.status_code == 404
        assert "nobody" in unknown.json()["detail"]
        bad = client.post(CALIBRATION, json={"protocol": "complete-ish"})
        assert bad.status_code == 422
        assert "protocol" in str(bad.json()["detail"])
        assert client.delete(CALIBRATION).status_code == 409  # nothing runs
        assert anonymous.post(CALIBRATION, json={}).status_code == 401
        with control_plane.client(MONITOR_TOKEN) as monitor:
            assert monitor.post(CALIBRATION, json={}).status_code == 403
            assert monitor.get(CALIBRATION).status_code == 200
        before = client.get(f"/api/devices/{DEVICE}/snapshots").json()

        started = client.post(CALIBRATION, json={"protocol": "practice"})
        assert started.status_code == 202, started.text
        again = client.post(CALIBRATION, json={"protocol": "practice"})
        assert again.status_code == 409
        assert "already running" in again.json()["detail"]
        cues.expect(lambda c: c.step == 1, what="the second cue", timeout_s=30)
        # While the protocol drives the motor, the status says so (it was an HTTP 500: a
        # motor command of source "calibration" had no watchdog name).
        wait_device_status(client, lambda s: s["watchdog"] == "calibration", timeout_s=10)
        cancelled = client.delete(CALIBRATION)
        assert cancelled.status_code == 200, cancelled.text
        assert cancelled.json()["state"] == "cancelled"
        cues.expect(lambda c: c.final, what="the final cue")
        events.expect(
            lambda e: e.service == "motor_bridge" and e.kind == "calibration_ended",
            what="the bridge holding the motor",
        )
        status = client.get(CALIBRATION).json()
        assert status["state"] == "cancelled"
        assert status["snapshot_id"] is None
        assert client.get(f"/api/devices/{DEVICE}/snapshots").json() == before
        actions = [e["action"] for e in client.get("/api/audit", params={"device": DEVICE}).json()]
        assert "calibration_cancelled" in actions
        assert "calibration_deployed" not in actions


def test_stopping_the_control_plane_cancels_a_running_calibration_cleanly(rig: Rig) -> None:
    cues, events, control_plane = rig.cues, rig.events, rig.control_plane
    with control_plane.client() as client:
        started = client.post(CALIBRATION, json={"protocol": "practice"})
        assert started.status_code == 202, started.text
    calibration_id = started.json()["calibration_id"]
    cues.expect(lambda c: c.step == 1, what="the second cue", timeout_s=30)
    assert control_plane.service.stop() == 0, control_plane.service.log()  # SIGTERM
    # Cancelled, not killed with its thread: the subject is told to relax and the bridge
    # holds the motor at once (calibration_ended), not after its lapse (calibration_lapsed).
    final = cues.expect(lambda c: c.final, what="the final cue")
    assert (final.calibration_id, final.text) == (calibration_id, "Calibration stopped: relax")
    ended = events.expect(
        lambda e: e.service == "motor_bridge" and e.kind.startswith("calibration_") and
        e.kind != "calibration_started",
        what="the bridge ending calibration control",
    )  # fmt: skip
    assert ended.kind == "calibration_ended", ended
    assert calibration_id in ended.text, ended
