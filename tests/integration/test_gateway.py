"""The sensor gateway as a real process over a real Zenoh router: a CSV replay with labels,
lockstep pacing against motor commands played by the test, the simulated subject, and the
serial line protocol over a pty."""

from __future__ import annotations

import contextlib
import csv
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from orthosis.intents import MotorCommand
from orthosis.sim.simulated_subject import SimulatedSubject
from orthosis.wire import keys
from orthosis.wire.keys import Modality
from orthosis.wire.messages import (
    EmgSample,
    Event,
    JointAngleSample,
    LabelSample,
    MotorCommandMessage,
    MotorPositionSample,
    PressureSample,
)
from orthosis_services.bus import Presence, wait_for_presence
from tests.integration.conftest import (
    READY_TIMEOUT_S,
    Collect,
    Collector,
    ServiceProcess,
    StartService,
    free_port,
    put_message,
)
from tests.unit.serial_frames import serial_script

MS = 1_000_000


def write_csv(path: Path, rows: int) -> list[dict[str, float]]:
    """A small log in the lab's format (the unnamed index column first) with every sensor."""
    header = ["", "gt", "time_elapsed", "motor_position"]
    header += [f"emg{i}" for i in range(8)] + ["imu_roll", "pressure0", "pressure1"]
    table = []
    for i in range(rows):
        row = {"": i, "gt": (i // 10) % 3, "time_elapsed": 2.0 + 0.01 * i}
        row["motor_position"] = -28 + 50 * i
        row |= {f"emg{c}": 20 + (i * 7 + c * 3) % 31 for c in range(8)}
        row |= {"imu_roll": 0.5 + 0.01 * i, "pressure0": 0.25 * (i % 4), "pressure1": 0.0}
        table.append(row)
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=header)
        writer.writeheader()
        writer.writerows(table)
    return table


def has_seq(seq: int) -> Callable[[Any], bool]:
    return lambda message: bool(message.seq == seq)


class Streams:
    """Collectors of everything the gateway publishes for one device."""

    def __init__(self, collect: Collect, device: str) -> None:
        self.emg: Collector[EmgSample] = collect(keys.sensor(device, Modality.EMG), EmgSample)
        self.motor: Collector[MotorPositionSample] = collect(
            keys.sensor(device, Modality.MOTOR), MotorPositionSample
        )
        self.imu: Collector[JointAngleSample] = collect(
            keys.sensor(device, Modality.IMU), JointAngleSample
        )
        self.pressure: Collector[PressureSample] = collect(
            keys.sensor(device, Modality.PRESSURE), PressureSample
        )
        self.labels: Collector[LabelSample] = collect(keys.label(device), LabelSample)
        self.events: Collector[Event] = collect(keys.events(device), Event)

    def event(self, kind: str, timeout_s: float = 20.0, **details: object) -> Event:
        return self.events.expect(
            lambda e: e.kind == kind and all(e.details.get(k) == v for k, v in details.items()),
            what=f"{kind} event {details}",
            timeout_s=timeout_s,
        )

    def expect_all(self, emg: int, others: int) -> None:
        """Wait until the last samples arrived: ``emg`` EMG samples, ``others`` of the rest
        (the end-of-source event travels at a lower priority and may overtake them)."""
        wanted: list[tuple[Collector[Any], int]] = [(self.emg, emg - 1)]
        wanted += [(c, others - 1) for c in (self.motor, self.imu, self.pressure, self.labels)]
        for collector, last in wanted:
            if not any(m.seq == last for m in collector.seen):
                collector.expect(has_seq(last), what=f"seq {last}")

    def drain_all(self) -> None:
        for collector in (self.emg, self.motor, self.imu, self.pressure, self.labels):
            collector.drain()


def go(session: zenoh.Session, device: str = "d1") -> Presence:
    """The test's own readiness, which a gateway started with ``--wait-for test`` awaits
    (present, and answering over the data path)."""
    return Presence(session, "test", [device])


def wait_exit(process: ServiceProcess, timeout_s: float = 30.0) -> int:
    code = process.process.wait(timeout_s)
    process.exit_code = code
    return code


def start_gateway(start_service: StartService, *args: str) -> ServiceProcess:
    return start_service("gateway", "gateway", ["d1"], "--device", "d1", *args)


def test_a_csv_recording_is_published_per_modality_with_labels(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    table = write_csv(tmp_path / "session.csv", 60)
    streams = Streams(collect, "d1")
    gateway = start_gateway(
        start_service, "--source", "csv", "--recording", str(tmp_path / "session.csv"),
        "--pacing", "asap", "--wait-for", "test",
    )  # fmt: skip
    token = go(session)
    finished = streams.event("source_finished")
    assert finished.details["samples"] == dict.fromkeys(
        ["motor", "imu", "pressure", "label", "emg"], 60
    )
    assert wait_exit(gateway) == 0
    token.close()
    streams.expect_all(60, 60)
    streams.drain_all()
    expected_times = [i * 10 * MS for i in range(60)]
    for collector, value_of, column in (
        (streams.emg, lambda m: m.emg, [[float(r[f"emg{c}"]) for c in range(8)] for r in table]),
        (streams.motor, lambda m: m.motor_position_counts, [r["motor_position"] for r in table]),
        (streams.imu, lambda m: m.joint_angle_rad, [r["imu_roll"] for r in table]),
        (streams.pressure, lambda m: m.pressure_n, [r["pressure0"] for r in table]),
        (streams.labels, lambda m: int(m.intent), [r["gt"] for r in table]),
    ):
        messages = collector.seen
        assert [m.seq for m in messages] == list(range(60)), collector.key_expr
        assert [m.sensor_time_ns for m in messages] == expected_times
        assert [value_of(m) for m in messages] == column, collector.key_expr
    assert {m.kind for m in streams.emg.seen} == {"envelope"}


def test_realtime_pacing_follows_sensor_time(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    write_csv(tmp_path / "session.csv", 101)  # 1 s of sensor time
    streams = Streams(collect, "d1")
    gateway = start_gateway(
        start_service, "--source", "csv", "--recording", str(tmp_path / "session.csv"),
        "--pacing", "realtime", "--speed", "2", "--wait-for", "test", "--linger",
    )  # fmt: skip
    token = go(session)
    first = streams.emg.expect(lambda m: m.seq == 0, what="the first EMG sample")
    started = time.monotonic()
    streams.emg.expect(lambda m: m.seq == 100, what="the last EMG sample")
    assert first.sensor_time_ns == 0
    # One second of sensor time at speed 2 cannot arrive in much less than half a second.
    assert time.monotonic() - started >= 0.45
    streams.event("source_finished")
    # --linger: still running and present after the end, until stopped (exit code 0).
    wait_for_presence(session, [keys.alive("d1", "gateway")], timeout_s=5.0)
    assert gateway.process.poll() is None
    assert gateway.stop() == 0
    token.close()


def play_motor_bridge(
    session: zenoh.Session, streams: Streams, ticks: range, *, stop_at: int | None = None
) -> None:
    """For each tick: wait for its EMG sample, check the gateway has not run ahead, answer
    with the tick's motor command — except at ``stop_at``, which is never answered."""
    for tick in ticks:

        def of_tick(message: EmgSample, tick: int = tick) -> bool:
            return message.seq == tick

        sample = streams.emg.expect(of_tick, what=f"EMG of tick {tick}")
        assert sample.sensor_time_ns == tick * 10 * MS
        assert not [m for m in streams.emg.drain() if m.seq > tick], "ran ahead of the motor"
        if tick == stop_at:
            return
        command = MotorCommandMessage(
            device="d1", seq=tick, sensor_time_ns=tick * 10 * MS,
            command=MotorCommand.EXTEND_TENDON, source="classifier", model_version=0,
        )  # fmt: skip
        put_message(session, keys.motor_command("d1"), command)


def test_lockstep_publishes_each_tick_after_the_previous_motor_command(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    write_csv(tmp_path / "session.csv", 30)
    streams = Streams(collect, "d1")
    gateway = start_gateway(
        start_service, "--source", "csv", "--recording", str(tmp_path / "session.csv"),
        "--pacing", "lockstep", "--lockstep-timeout-s", "20", "--wait-for", "test",
    )  # fmt: skip
    token = go(session)
    play_motor_bridge(session, streams, range(30))
    streams.event("source_finished")
    assert wait_exit(gateway) == 0
    token.close()
    streams.expect_all(30, 30)
    streams.drain_all()
    for collector in (streams.motor, streams.imu, streams.pressure, streams.labels):
        assert [m.seq for m in collector.seen] == list(range(30)), collector.key_expr


def test_lockstep_times_out_with_an_event_and_exit_code_1(
    router_endpoint: str, session: zenoh.Session, collect: Collect, tmp_path: Path
) -> None:
    write_csv(tmp_path / "session.csv", 30)
    streams = Streams(collect, "d1")
    command = [
        sys.executable, "-m", "orthosis_services.gateway", "--connect", router_endpoint,
        "--device", "d1", "--source", "csv", "--recording", str(tmp_path / "session.csv"),
        "--pacing", "lockstep", "--lockstep-timeout-s", "1", "--wait-for", "test",
    ]  # fmt: skip
    log_path = tmp_path / "gateway.log"
    with log_path.open("wb") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_for_presence(session, [keys.alive("d1", "gateway")], timeout_s=READY_TIMEOUT_S)
        token = go(session)
        play_motor_bridge(session, streams, range(30), stop_at=12)
        timeout = streams.event("lockstep_timeout", tick=12)
        assert timeout.severity == "error"
        assert process.wait(30) == 1, log_path.read_text()
        token.close()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    streams.emg.drain()
    assert max(m.seq for m in streams.emg.seen) == 12  # nothing after the unanswered tick


def test_the_simulated_subject_streams_one_seed_per_device(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    d1, d2 = Streams(collect, "d1"), Streams(collect, "d2")
    gateway = start_service(
        "gateway", "gateway", ["d1", "d2"], "--device", "d1", "--device", "d2",
        "--seed", "5", "--duration-s", "1", "--pacing", "realtime", "--speed", "4",
        "--wait-for", "test",
    )  # fmt: skip
    tokens = [go(session, "d1"), go(session, "d2")]
    for streams, seed in ((d1, 5), (d2, 6)):
        streams.event("source_finished")
        streams.expect_all(50, 100)
        streams.drain_all()
        expected = SimulatedSubject(seed).session(1.0)
        np.testing.assert_array_equal([m.emg for m in streams.emg.seen], expected.emg.values)
        np.testing.assert_array_equal(
            [m.sensor_time_ns for m in streams.motor.seen], expected.motor.times_ns
        )
        np.testing.assert_array_equal(
            [m.motor_position_counts for m in streams.motor.seen], expected.motor.values
        )
        np.testing.assert_array_equal(
            [int(m.intent) for m in streams.labels.seen], expected.labels.intents
        )
        assert all(m.device == streams.emg.seen[0].device for m in streams.emg.seen)
    assert wait_exit(gateway) == 0
    for token in tokens:
        token.close()


@pytest.fixture
def pty_pair() -> Iterator[tuple[int, str]]:
    """The master end of a pseudo-terminal (the test plays the microcontroller) and the path
    of its slave end (the gateway's serial port)."""
    master, slave = os.openpty()
    path = os.ttyname(slave)
    yield master, path
    os.close(slave)
    with contextlib.suppress(OSError):  # the test may have closed it to hang up
        os.close(master)


def test_the_serial_adapter_over_a_pty(
    session: zenoh.Session,
    collect: Collect,
    start_service: StartService,
    pty_pair: tuple[int, str],
) -> None:
    master, port = pty_pair
    streams = Streams(collect, "d1")
    gateway = start_gateway(start_service, "--source", "serial", "--port", port, "--no-reconnect")
    lines, problems = serial_script()
    for line in lines:
        os.write(master, line)
    streams.emg.expect(lambda m: m.seq == 3, what="the fourth good EMG frame")
    streams.motor.expect(lambda m: m.seq == 1, what="the second motor frame")
    streams.event("device_boot")  # the boot frame came first
    for reason, count in problems:
        event = streams.event("rejected", reason=reason)
        assert event.details["topic"] == "source"
        assert event.details["count"] == count
    streams.drain_all()
    assert [(m.seq, m.sensor_time_ns) for m in streams.emg.seen] == [
        (0, 0), (1, 20 * MS), (2, 40 * MS), (3, 60 * MS),
    ]  # fmt: skip
    assert [(m.seq, m.motor_position_counts) for m in streams.motor.seen] == [(0, -28), (1, 1000)]
    os.close(master)  # the device hangs up: a finite source that ended
    streams.event("source_finished")
    assert wait_exit(gateway) == 0


def test_bad_settings_and_sources_are_refused(router_endpoint: str, tmp_path: Path) -> None:
    base = [sys.executable, "-m", "orthosis_services.gateway", "--connect", router_endpoint]

    def run(*args: str) -> subprocess.CompletedProcess[bytes]:
        return subprocess.run([*base, *args], capture_output=True, timeout=60, check=False)

    no_recording = run("--device", "d1", "--source", "csv")
    assert no_recording.returncode == 2
    assert b"--recording" in no_recording.stderr
    lockstep_serial = run("--device", "d1", "--source", "serial", "--port", "/dev/null",
                          "--pacing", "lockstep")  # fmt: skip
    assert lockstep_serial.returncode == 2
    (tmp_path / "bad.csv").write_text(",gt,emg0\n0,7,1\n")
    bad_file = run("--device", "d1", "--source", "csv", "--recording", str(tmp_path / "bad.csv"))
    assert bad_file.returncode == 1
    assert b"bad.csv" in bad_file.stderr
    missing_port = run("--device", "d1", "--source", "serial", "--port", str(tmp_path / "none"))
    assert missing_port.returncode == 1
    no_router = subprocess.run(
        [sys.executable, "-m", "orthosis_services.gateway", "--device", "d1",
         "--connect", f"tcp/127.0.0.1:{free_port()}"],
        capture_output=True, timeout=60, check=False,
    )  # fmt: skip
    assert no_router.returncode == 1
