"""``orthosis up`` as a real process: its embedded router, its children, their readiness,
supervision and a clean stop."""

from __future__ import annotations

import itertools
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
import zenoh
from mcap.reader import make_reader

from orthosis.intents import MotorCommand
from orthosis.wire import keys
from orthosis.wire.messages import (
    EmgSample,
    Event,
    FeatureVector,
    IntentMessage,
    JointAngleSample,
    LabelSample,
    LearnerOutputs,
    MotorCommandMessage,
    MotorPositionSample,
    PressureSample,
)
from orthosis_services.bus import wait_for_presence
from tests.integration.conftest import Collector, free_port
from tests.integration.launcher_harness import (
    UP_TIMEOUT_S,
    Launcher,
    children_of,
    wait_until_gone,
)

MS = 1_000_000
TICK_NS = 10 * MS


def assert_stopped_cleanly(launcher: Launcher, children: dict[int, str]) -> None:
    assert launcher.stop() == 0, launcher.output()
    assert wait_until_gone(list(children)) == [], f"children survived: {children}"


def assert_finished_recording(launcher: Launcher, *topics: str) -> None:
    [recording] = launcher.recordings()
    with recording.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None, f"{recording} was not finished"
        counts = topic_counts(reader)
    for topic in topics:
        assert counts.get(topic, 0) > 0, f"nothing on {topic} in {recording}: {counts}"


def topic_counts(reader: Any) -> dict[str, int]:
    counts: dict[str, int] = {}
    for _, channel, _ in reader.iter_messages():
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def test_up_runs_supervises_and_stops_the_services_that_exist(
    launch: Callable[..., Launcher], connect: Callable[[Launcher], zenoh.Session]
) -> None:
    launcher = launch("--services", "motor_bridge,recorder", "--device", "d1", "--device", "d2")
    banner = launcher.wait_up()
    assert launcher.endpoint in banner
    assert "orthosis/d1/**" in banner
    assert "orthosis/d2/**" in banner
    session = connect(launcher)
    ready = [keys.alive(d, s) for d in ("d1", "d2") for s in ("motor_bridge", "recorder")]
    wait_for_presence(session, ready, timeout_s=10.0)
    children = children_of(launcher.process.pid)
    assert sorted(command.split()[2] for command in children.values()) == [
        "orthosis_services.motor_bridge",
        "orthosis_services.recorder",
    ]
    assert set(launcher.pids_file().values()) == set(children)

    # A killed service is noticed, announced on the bus and restarted; it comes back.
    events = Collector(session, keys.events("d1"), Event)
    bridge_pid = launcher.pids_file()["motor_bridge"]
    os.kill(bridge_pid, signal.SIGKILL)
    exited = events.expect(lambda e: e.kind == "service_exited", what="the exit", timeout_s=30)
    assert exited.details["service"] == "motor_bridge"
    assert exited.details["exit_code"] == -signal.SIGKILL
    events.expect(lambda e: e.kind == "service_restarted", what="the restart", timeout_s=30)
    wait_for_presence(session, [keys.alive("d1", "motor_bridge")], timeout_s=30.0)
    events.close()
    children = children_of(launcher.process.pid)
    assert bridge_pid not in children
    assert len(children) == 2

    assert_stopped_cleanly(launcher, children)
    assert_finished_recording(launcher, keys.motor_state("d1"), keys.motor_state("d2"))
    assert f"recording   {launcher.recordings()[0]}" in banner  # the exact file, announced
    log = (launcher.state_dir / "logs/latest/motor_bridge.log").read_text()
    assert log.count("starting motor_bridge") == 2


def test_a_killed_launcher_takes_every_service_with_it(
    launch: Callable[..., Launcher],
) -> None:
    # kill -9 leaves no time to stop anything: the services must notice on their own, by the
    # lifeline pipe whose last writer dies with the launcher, and stop (the bridge last).
    launcher = launch("--services", "motor_bridge,recorder,control_plane", "--device", "d1")
    launcher.wait_up()
    children = children_of(launcher.process.pid)
    assert len(children) == 3, children
    launcher.process.kill()
    launcher.process.wait()
    assert wait_until_gone(list(children), timeout_s=15.0) == [], f"orphans: {children}"


def test_up_names_the_service_that_does_not_come_up_and_stops_the_others(
    launch: Callable[..., Launcher],
) -> None:
    # A setting the motor bridge refuses: it exits at once with a validation error.
    launcher = launch(
        "--services", "motor_bridge,recorder",
        env={"ORTHOSIS_MOTOR_BRIDGE_WATCHDOG_TIMEOUT_MS": "-1"},
    )  # fmt: skip
    assert launcher.process.wait(UP_TIMEOUT_S) == 1, launcher.output()
    errors = launcher.stderr.read_text()
    assert "motor_bridge exited with code 2 during start-up" in errors
    assert "watchdog_timeout_ms" in errors  # the end of its log says why
    log = (launcher.state_dir / "logs/latest/launcher.log").read_text()
    started = [int(pid) for pid in re.findall(r"started \w+ \(pid (\d+)\)", log)]
    assert len(started) == 2  # the recorder had started too
    assert wait_until_gone(started) == []
    assert launcher.pids_file() == {}


def test_up_refuses_a_port_in_use_naming_its_holder(
    launch: Callable[..., Launcher], router_endpoint: str
) -> None:
    # This test process listens on the router's port (the fixture's router).
    launcher = launch("--services", "motor_bridge", listen=router_endpoint)
    assert launcher.process.wait(UP_TIMEOUT_S) == 1, launcher.output()
    port = router_endpoint.rsplit(":", 1)[1]
    errors = launcher.stderr.read_text()
    assert f"the router's port {port} ({router_endpoint}) is in use by pid {os.getpid()}" in errors
    assert not (launcher.state_dir / "logs").exists()  # refused before anything started


def test_up_refuses_a_busy_control_plane_port_naming_its_holder(
    launch: Callable[..., Launcher],
) -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        launcher = launch("--services", "control_plane", "--control-plane-port", str(port))
        assert launcher.process.wait(UP_TIMEOUT_S) == 1, launcher.output()
    errors = launcher.stderr.read_text()
    assert f"the control plane's port {port}" in errors
    assert f"in use by pid {os.getpid()}" in errors


def test_up_refuses_to_run_beside_a_live_launcher_of_its_state_dir(
    launch: Callable[..., Launcher],
) -> None:
    first = launch("--services", "motor_bridge")
    first.wait_up()
    second = launch("--services", "motor_bridge", "--state-dir", str(first.state_dir))
    assert second.process.wait(UP_TIMEOUT_S) == 1, second.output()
    assert (
        f"another `orthosis up` (pid {first.process.pid}) is running" in second.stderr.read_text()
    )
    assert first.process.poll() is None  # untouched
    assert first.stop() == 0


def test_up_stops_what_a_dead_launcher_left_running(
    launch: Callable[..., Launcher], tmp_path: Path
) -> None:
    # A dead launcher's run, as it would be after the launcher vanished without its services
    # noticing: its pids.json names a process still running as a recorder.
    state = tmp_path / "state"
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    run = state / "logs" / f"20260101T000000Z-{gone.pid}"
    run.mkdir(parents=True)
    orphan = subprocess.Popen(
        [sys.executable, "-c", "import time; time.sleep(600)", "orthosis_services.recorder"]
    )
    try:
        (run / "pids.json").write_text(json.dumps({"recorder": orphan.pid}))
        (state / "logs" / "latest").symlink_to(run.name, target_is_directory=True)
        launcher = launch("--services", "motor_bridge", "--state-dir", str(state))
        launcher.wait_up()
        assert orphan.wait(10) == -signal.SIGTERM
        errors = launcher.stderr.read_text()
        assert f"left running: recorder (pid {orphan.pid}); stopping them" in errors
        assert launcher.stop() == 0
    finally:
        orphan.kill()
        orphan.wait()


def test_up_refuses_unknown_services(launch: Callable[..., Launcher]) -> None:
    launcher = launch("--services", "motor_bridge,teleporter")
    assert launcher.process.wait(UP_TIMEOUT_S) == 2
    assert "unknown service(s) teleporter" in launcher.stderr.read_text()


# --- the whole system ----------------------------------------------------------------------


def in_window(messages: list[Any], start_ns: int, length_ns: int) -> set[int]:
    return {m.seq for m in messages if start_ns <= m.sensor_time_ns < start_ns + length_ns}


def assert_control_plane_answers(banner: str, device: str) -> None:
    """The URL the banner prints serves the page, and its token reads the API."""
    found = re.search(r"control +(http://127\.0\.0\.1:\d+/)#token=(\S+)", banner)
    assert found is not None, banner
    url, token = found.groups()
    assert httpx.get(url, timeout=10.0).status_code == 200  # the page, no token needed
    headers = {"Authorization": f"Bearer {token}"}
    answer = httpx.get(f"{url}api/devices/{device}", headers=headers, timeout=10.0)
    assert answer.status_code == 200, answer.text
    assert "control_plane" in answer.json()["services"]
    assert httpx.get(f"{url}api/devices", timeout=10.0).status_code == 401


def test_up_brings_the_whole_pipeline_to_100_hz(
    launch: Callable[..., Launcher], connect: Callable[[Launcher], zenoh.Session]
) -> None:
    launcher = launch("--seed", "3", "--control-plane-port", str(free_port()))
    banner = launcher.wait_up()
    session = connect(launcher)
    device = "sim1"
    assert_control_plane_answers(banner, device)
    streams: dict[str, Collector[Any]] = {
        "emg": Collector(session, keys.sensor(device, keys.Modality.EMG), EmgSample),
        "imu": Collector(session, keys.sensor(device, keys.Modality.IMU), JointAngleSample),
        "pressure": Collector(session, keys.sensor(device, keys.Modality.PRESSURE), PressureSample),
        "motor": Collector(session, keys.sensor(device, keys.Modality.MOTOR), MotorPositionSample),
        "features": Collector(session, keys.features(device), FeatureVector),
        "learners": Collector(session, keys.learners(device), LearnerOutputs),
        "intent": Collector(session, keys.intent(device), IntentMessage),
        "command": Collector(session, keys.motor_command(device), MotorCommandMessage),
        "truth": Collector(session, keys.simulation_truth(device), LabelSample),
    }
    for name, collector in streams.items():
        collector.expect(lambda _m: True, what=f"{name} flowing", timeout_s=60)

    # Rate in sensor time: a 2 s window, starting 1 s after the first intent seen.
    intents = streams["intent"]
    start_ns = intents.seen[0].sensor_time_ns + 1_000 * MS
    window_ns = 2_000 * MS
    for name in ("features", "learners", "intent"):
        streams[name].expect(
            lambda m: m.sensor_time_ns >= start_ns + window_ns,
            what=f"{name} past the window",
            timeout_s=60,
        )
    expected_ticks = window_ns // TICK_NS
    for name in ("features", "learners", "intent"):
        seqs = in_window(streams[name].seen, start_ns, window_ns)
        # DROP delivery may lose a sample on a busy machine; a 100 Hz stream loses few.
        assert 0.95 * expected_ticks <= len(seqs) <= expected_ticks, (name, len(seqs))
    # Motor commands flow too, one per intent the bridge accepts; it rightly refuses intents
    # that lag the features by more than its watchdog timeout (stale_intent), so no rate here.
    streams["command"].drain()
    intents.drain()  # after the commands: every commanded intent is in
    classifier = [m for m in streams["command"].seen if m.source == "classifier"]
    assert in_window(classifier, start_ns, window_ns)
    # Every classifier command answers an intent. This test's own subscription is as lossy
    # as any DATA/CONTROL subscriber (DROP), so on a busy machine it may miss an intent the
    # bridge did get: a few unseen ones are the test's loss, many would be the bridge's.
    unseen = {m.seq for m in classifier} - {m.seq for m in intents.seen}
    assert len(unseen) <= max(2, len(classifier) // 100), sorted(unseen)
    # Tick k lies at k·10 ms of sensor time (up to the stream's origin).
    origins = {m.sensor_time_ns - m.seq * TICK_NS for m in [*intents.seen, *classifier]}
    assert len(origins) == 1, sorted(origins)[:5]
    assert_encoder_follows_each_switch(streams["command"], streams["motor"])
    streams["truth"].drain()
    truth = in_window(streams["truth"].seen, start_ns, window_ns)
    assert len(truth) >= 0.95 * expected_ticks, f"simulation truth: {len(truth)} in the window"
    for collector in streams.values():
        collector.close()

    children = children_of(launcher.process.pid)
    assert len(children) == 8, children
    assert_stopped_cleanly(launcher, children)
    assert_finished_recording(
        launcher,
        keys.sensor(device, keys.Modality.EMG),
        keys.features(device),
        keys.learners(device),
        keys.intent(device),
        keys.motor_command(device),
        keys.simulation_truth(device),
    )


MOTION_COUNTS = 20.0  # well above the encoder's rounding, far below a 5,000-count stroke
RESPONSE_NS = 1_500 * MS


def command_switches(
    commands: list[MotorCommandMessage], until_ns: int
) -> list[tuple[int, MotorCommand]]:
    """Where the classifier's command changes, up to ``until_ns`` of sensor time."""
    classifier = [m for m in commands if m.source == "classifier"]
    return [
        (now.sensor_time_ns, now.command)
        for before, now in itertools.pairwise(classifier)
        if now.command != before.command and now.sensor_time_ns <= until_ns
    ]


def assert_encoder_follows_each_switch(
    commands: Collector[MotorCommandMessage],
    encoder: Collector[MotorPositionSample],
    *,
    switches_wanted: int = 3,
    timeout_s: float = 60.0,
) -> None:
    """At every switch of the classifier's command, the emulated motor's encoder (which the
    device reports, closing the loop) moves in the commanded direction within 1.5 s. Waits
    for ``switches_wanted`` switches (the subject holds each intent for seconds)."""
    deadline = time.monotonic() + timeout_s
    while True:
        commands.drain()
        encoder.drain()
        last_ns = max((m.sensor_time_ns for m in encoder.seen), default=0)
        switches = command_switches(commands.seen, last_ns - RESPONSE_NS)
        if len(switches) >= switches_wanted or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert len(switches) >= switches_wanted, f"the classifier switched only at {switches}"
    positions = sorted((m.sensor_time_ns, m.motor_position_counts) for m in encoder.seen)
    for time_ns, command in switches:
        start = [counts for t, counts in positions if t <= time_ns]
        after = [counts for t, counts in positions if time_ns < t <= time_ns + RESPONSE_NS]
        assert start, f"no encoder sample before the switch at {time_ns / 1e9:.2f} s"
        assert after, f"no encoder sample after the switch at {time_ns / 1e9:.2f} s"
        if command == MotorCommand.RETRACT_TENDON:
            moved = max(after) - start[-1]
        else:
            moved = start[-1] - min(after)
        assert moved >= MOTION_COUNTS, (
            f"{command.name} at {time_ns / 1e9:.2f} s: the encoder moved {moved:.0f} counts "
            "that way within 1.5 s"
        )


# --- deployment examples -------------------------------------------------------------------

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


@pytest.mark.parametrize("name", ["zenoh-router-clinic.json5", "zenoh-client-service.json5"])
def test_deploy_configs_are_zenoh_configs(name: str) -> None:
    # Config.from_file checks every key and value (ACL message kinds, TLS fields...), so a
    # typo fails here instead of in a clinic.
    config = zenoh.Config.from_file(str(DEPLOY / name))
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("transport/link/tls/enable_mtls")) is True
