"""The serial protocol's version-2 frames in both directions, the firmware's precedence and
heartbeat timeout, the emulated device's uplink, and the serial motor driver over a real pty
(the test plays the device)."""

from __future__ import annotations

import os
import threading
import time
import tty
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from orthosis.intents import MotorCommand
from orthosis.sim.simulated_subject import SimulatedSubject
from orthosis.wire.keys import Modality
from orthosis_services.device_emulator.device_port import TRANSMIT_BUFFER_BYTES, DevicePort
from orthosis_services.device_emulator.emulated_device import EmulatedOrthosis
from orthosis_services.device_emulator.firmware import Firmware, FirmwareStatus
from orthosis_services.device_emulator.uplink import Uplink
from orthosis_services.gateway.serial_source import SerialLineSource
from orthosis_services.gateway.sources import ButtonReading, DeviceReading, ScalarReading
from orthosis_services.motor_bridge.serial_motor import SerialMotorDriver, serial_port_opener
from orthosis_services.serial_link.frames import (
    MOTOR_EXTEND,
    MOTOR_HOLD,
    MOTOR_RETRACT,
    FrameError,
    encode_frame,
    parse_line,
)
from orthosis_services.serial_link.serial_port import SerialPort

MS_US = 1_000


def line(frame: bytes) -> bytes:
    return frame.rstrip(b"\n")


def test_version_2_frames_parse_in_their_direction_only() -> None:
    boot = parse_line(line(encode_frame("B", 0, 0, ("fw-2.0", 2))))
    assert boot is not None
    assert (boot.firmware, boot.protocol) == ("fw-2.0", 2)
    legacy = parse_line(line(encode_frame("B", 0, 0, ("fw-1.2",))))
    assert legacy is not None
    assert legacy.protocol == 1
    imu = parse_line(line(encode_frame("I", 3, 30_000, (1.25, 0.25))))
    assert imu is not None
    assert imu.values == (1.25, 0.25)
    command = parse_line(line(encode_frame("C", 1, 5, (MOTOR_RETRACT,))), "down")
    assert command is not None
    assert command.values == (2.0,)
    bad = {
        ("up", encode_frame("C", 1, 5, (1,))): "unknown_type",  # a command is not uplink
        ("down", encode_frame("M", 1, 5, (1,))): "unknown_type",
        ("up", encode_frame("K", 1, 5, (2,))): "bad_field",  # a button is 0 or 1
        ("up", encode_frame("S", 1, 5, (3, 1, 0))): "bad_field",  # no motor mode 3
        ("up", encode_frame("S", 1, 5, (0, 1, 1.5))): "bad_field",  # a count is whole
        ("down", encode_frame("C", 1, 5, (7,))): "bad_field",
        ("up", encode_frame("I", 1, 5, (1.0,))): "wrong_field_count",
    }
    for (direction, frame), reason in bad.items():
        with pytest.raises(FrameError) as error:
            parse_line(line(frame), direction)  # type: ignore[arg-type]
        assert error.value.reason == reason, frame


def commands(*modes: int, start_us: int = 0, step_us: int = 10 * MS_US) -> bytes:
    return b"".join(
        encode_frame("C", seq, start_us + seq * step_us, (mode,)) for seq, mode in enumerate(modes)
    )


def test_the_firmware_holds_without_heartbeat_and_the_button_wins() -> None:
    firmware = Firmware(heartbeat_timeout_us=250 * MS_US)
    assert firmware.drive(0) == "hold"  # power-up: no host yet
    firmware.receive(commands(MOTOR_RETRACT), 0)
    assert firmware.drive(100 * MS_US) == "retract"
    assert firmware.drive(250 * MS_US) == "retract"
    assert firmware.drive(251 * MS_US) == "hold"  # the host fell silent
    assert firmware.status(251 * MS_US) == FirmwareStatus(MOTOR_HOLD, False, 0)
    firmware.button_pressed = True
    assert firmware.drive(251 * MS_US) == "retract"  # the button needs no host
    firmware.receive(encode_frame("C", 1, 300 * MS_US, (MOTOR_EXTEND,)), 300 * MS_US)
    assert firmware.drive(300 * MS_US) == "retract"  # and wins over it
    firmware.button_pressed = False
    assert firmware.drive(300 * MS_US) == "extend"


def test_the_firmware_counts_bad_lines_and_a_reconnected_host_restarts_its_numbering() -> None:
    firmware = Firmware()
    data = commands(MOTOR_EXTEND, MOTOR_RETRACT) + b"$C,9,9,2*0000\n" + b"junk\n"
    data += encode_frame("C", 1, 30 * MS_US, (MOTOR_HOLD,))  # a repeated seq
    # Arbitrary chunking, as a UART delivers it.
    errors = [e for i in range(0, len(data), 7) for e in firmware.receive(data[i : i + 7], 0)]
    assert [e.reason for e in errors] == ["bad_checksum", "bad_framing", "out_of_order_seq"]
    assert firmware.rx_errors == 3
    assert firmware.drive(0) == "retract"  # the bad lines changed nothing
    firmware.receive(encode_frame("B", 0, 40 * MS_US, ("host", 2)), 0)
    firmware.receive(encode_frame("C", 0, 50 * MS_US, (MOTOR_EXTEND,)), 0)
    assert firmware.drive(0) == "extend"
    assert firmware.rx_errors == 3


def uplink_readings(data: bytes) -> list[DeviceReading | FrameError]:
    """What the gateway's serial source makes of the bytes (order checks included)."""
    source = SerialLineSource(_Bytes(data))
    out: list[DeviceReading | FrameError] = list(source.readings(threading.Event(), _Quiet()))
    return out


class _Bytes:
    def __init__(self, data: bytes) -> None:
        self._data: bytes | None = data

    def read_some(self, timeout_s: float) -> bytes | None:
        data, self._data = self._data, None
        return data

    def close(self) -> None:
        """Nothing to release."""


class _Quiet:
    def __init__(self) -> None:
        self.problems: list[str] = []

    def problem(self, reason: str, text: str, *, count: int = 1) -> None:
        self.problems.append(reason)

    def notice(self, kind: str, text: str, *, severity: str = "info") -> None:
        """Not looked at here."""


def test_the_uplink_of_a_tick_reads_back_as_the_simulated_streams() -> None:
    generator = SimulatedSubject(2).generator(motor_control="device")
    uplink = Uplink()
    data = uplink.boot(0)
    blocks = []
    status = FirmwareStatus(MOTOR_HOLD, False, 0)
    for tick in range(20):
        block = generator.next_block(0.01)
        blocks.append(block)
        data += uplink.tick(block, button_pressed=tick >= 10, status=status)
    source = SerialLineSource(_Bytes(data))
    report = _Quiet()
    readings = list(source.readings(threading.Event(), report))
    assert report.problems == []
    joints = [r for r in readings if isinstance(r, ScalarReading) and r.modality == Modality.IMU]
    expected = [float(np.asarray(b.joint_angle.values)[0]) for b in blocks]
    # Two IMUs at 5 decimals each: their difference is within 1e-5 of the simulated joint.
    assert [r.value for r in joints] == pytest.approx(expected, abs=1.1e-5)
    motors = [r.value for r in readings if isinstance(r, ScalarReading) and r.modality == "motor"]
    assert motors == [round(float(np.asarray(b.motor.values)[0])) for b in blocks]
    buttons = [(r.sensor_time_ns, r.pressed) for r in readings if isinstance(r, ButtonReading)]
    assert buttons == [(0, False), (100_000_000, True)]  # changes only; repeats are absorbed


def test_the_device_drives_the_subjects_motor_only_when_told() -> None:
    generator = SimulatedSubject(4).generator(motor_control="device")
    start = generator.motor_position_counts
    generator.next_block(0.5)
    assert generator.motor_position_counts == start  # powered up holding
    generator.drive_motor("retract")
    generator.next_block(1.0)
    retracted = generator.motor_position_counts
    assert retracted > start + 4_000
    generator.drive_motor("hold")
    generator.next_block(0.5)
    assert generator.motor_position_counts == retracted
    scripted = SimulatedSubject(4).generator()
    with pytest.raises(ValueError, match="motor_control"):
        scripted.drive_motor("retract")


@pytest.fixture
def device_side(tmp_path: Path) -> Iterator[DevicePort]:
    port = DevicePort(tmp_path / "d1.tty")
    yield port
    port.close()


def read_commands(port: DevicePort, firmware: Firmware, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        firmware.receive(port.read(), 0)
        time.sleep(0.01)


def is_connected(driver: SerialMotorDriver) -> bool:
    return driver.connected  # a call: mypy does not narrow a property across updates


def test_the_serial_motor_driver_sends_commands_heartbeats_and_reconnects(
    device_side: DevicePort,
) -> None:
    firmware = Firmware()
    clock = [0]  # the bridge's monotonic clock, stepped by hand
    driver = SerialMotorDriver(
        serial_port_opener(str(device_side.link), 115_200), start_ns=0, description="test"
    )
    assert is_connected(driver)
    driver.command(MotorCommand.RETRACT_TENDON)
    read_commands(device_side, firmware, 0.1)
    assert firmware.drive(0) == "retract"
    sent = firmware.commands_received
    for step in range(1, 11):  # 0.5 s of bridge loops: ten heartbeats at 50 ms
        clock[0] = step * 50_000_000
        driver.update(clock[0])
    read_commands(device_side, firmware, 0.1)
    assert firmware.commands_received - sent == 10
    assert firmware.rx_errors == 0
    device_side.unplug()
    driver.update(clock[0] + 60_000_000)  # the heartbeat finds the port gone
    assert not is_connected(driver)
    driver.update(clock[0] + 100_000_000)  # too soon to retry, and nothing to open
    assert not is_connected(driver)
    device_side.plug()
    driver.hold()  # decided while unplugged
    driver.update(clock[0] + 700_000_000)
    assert is_connected(driver)
    firmware = Firmware()  # a fresh parse of the new line
    read_commands(device_side, firmware, 0.1)
    assert firmware.drive(0) == "hold"
    assert firmware.commands_received == 1
    assert firmware.rx_errors == 0  # the host's B frame restarted the numbering cleanly
    driver.close()


def test_the_emulated_port_sends_only_to_a_listening_host(device_side: DevicePort) -> None:
    device_side.write(b"#nobody listens\n")
    assert device_side.bytes_dropped == len(b"#nobody listens\n")
    host = SerialPort(str(device_side.link), 115_200)
    try:
        device_side.write(b"#hello\n")
        received = b""
        deadline = time.monotonic() + 2.0
        while b"\n" not in received and time.monotonic() < deadline:
            received += host.read_some(0.1) or b""
        assert received == b"#hello\n"
    finally:
        host.close()


def test_a_pty_echo_would_not_fool_the_firmware() -> None:
    # Why DevicePort sets the slave raw: with the default line discipline the device reads
    # its own frames back as if the host had sent them.
    master, slave = os.openpty()
    try:
        tty.setraw(slave)
        os.write(master, encode_frame("M", 0, 0, (5,)))
        time.sleep(0.05)
        os.set_blocking(master, False)
        with pytest.raises(BlockingIOError):
            os.read(master, 100)
    finally:
        os.close(master)
        os.close(slave)


def run_orthosis(seed: int, ticks: int) -> tuple[bytes, list[int]]:
    """An emulated orthosis commanded by a scripted host: retract at tick 20, silence from
    tick 60 (the heartbeat lapses), the button from tick 120."""
    orthosis = EmulatedOrthosis(seed, heartbeat_timeout_us=250 * MS_US)
    sent = [orthosis.boot_frame]
    truths = []
    for tick in range(ticks):
        host = b""
        if 20 <= tick < 60 and tick % 5 == 0:
            host = encode_frame("C", tick, tick * 10 * MS_US, (MOTOR_RETRACT,))
        orthosis.firmware.button_pressed = tick >= 120
        out, truth = orthosis.tick(host, _Quiet())
        sent.append(out)
        truths.append(int(truth.intent))
    return b"".join(sent), truths


def test_the_emulated_orthosis_is_deterministic_for_a_seed() -> None:
    first, truths = run_orthosis(5, 160)
    again, truths_again = run_orthosis(5, 160)
    other, _ = run_orthosis(6, 160)
    assert first == again
    assert truths == truths_again
    assert first != other
    motor = [
        r.value
        for r in uplink_readings(first)
        if isinstance(r, ScalarReading) and r.modality == Modality.MOTOR
    ]
    assert motor[20] == motor[0]  # held until the first command
    assert motor[59] > motor[21] + 1_000  # retracting while commanded
    held = motor[90:120]  # 250 ms after the last command the firmware holds
    assert max(held) == min(held)
    assert motor[159] > motor[119] + 500  # the button retracts without any host


def test_the_button_is_passed_on_at_each_change_and_once_a_second_as_it_stays() -> None:
    # The device repeats K every 100 ms: pressed at 0.3 s, held to 2.5 s, then released.
    frames = b"".join(
        encode_frame("K", seq, seq * 100 * MS_US, (int(3 <= seq < 25),)) for seq in range(30)
    )
    buttons = [
        (r.sensor_time_ns // 1_000_000, r.pressed)
        for r in uplink_readings(frames)
        if isinstance(r, ButtonReading)
    ]
    assert buttons == [(0, False), (300, True), (1_300, True), (2_300, True), (2_500, False)]


def test_a_reader_opening_late_gets_the_present_not_the_backlog(device_side: DevicePort) -> None:
    # The motor bridge holds the port open and never reads it: seconds of frames queue up
    # (in the kernel and in the device's buffer) before the gateway opens the port.
    writer = SerialPort(str(device_side.link), 115_200)
    try:
        backlog_ticks = 1_000  # 10 s of motor frames, far more than any buffer holds
        for tick in range(backlog_ticks):
            device_side.write(encode_frame("M", tick, tick * 10 * MS_US, (tick,)))
        reader = SerialPort(str(device_side.link), 115_200, discard_pending_input=True)
        try:
            for tick in range(backlog_ticks, backlog_ticks + 20):
                device_side.write(encode_frame("M", tick, tick * 10 * MS_US, (tick,)))
                time.sleep(0.01)
            received = b""
            deadline = time.monotonic() + 2.0
            while received.count(b"\n") < 10 and time.monotonic() < deadline:
                received += reader.read_some(0.1) or b""
        finally:
            reader.close()
    finally:
        writer.close()
    frames = [f for f in (parse_line(x) for x in received.split(b"\n")[1:-1]) if f is not None]
    ticks = [frame.seq for frame in frames]
    assert ticks, received[:200]
    # What arrives is recent and contiguous: about the device's transmit buffer of the
    # backlog (a margin for the frames in flight; no seconds-old ones), then the present,
    # without a jump.
    frame_bytes = len(encode_frame("M", backlog_ticks, backlog_ticks * 10 * MS_US, (999,)))
    assert ticks[0] >= backlog_ticks - 2 * TRANSMIT_BUFFER_BYTES // frame_bytes, ticks[:5]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))
