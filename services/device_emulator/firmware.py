"""The orthosis's microcontroller, as firmware would run it: pure logic, time passed in.

It parses the host's downlink (``C`` motor commands, ``B`` host connect) and decides what the
motor does, highest precedence first:

1. **Button pressed**: retract the tendon (the hand opens), whatever the host says and
   whether or not a host is there: the emergency button is wired to the microcontroller.
2. **Heartbeat lost**: hold the motor in place when no valid ``C`` frame arrived within
   ``heartbeat_timeout_us`` (a dead PC, a pulled cable, a hung bridge). Also at power-up,
   until the first command.
3. **Host command**: the mode of the latest ``C`` frame (hold, extend, retract).

Every bad downlink line is counted in ``rx_errors`` (reported up in ``S`` frames) and changes
nothing.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

from orthosis.sim.simulated_session import MotorDrive
from orthosis_services.serial_link.frame_order import FrameOrder
from orthosis_services.serial_link.frames import (
    MOTOR_EXTEND,
    MOTOR_HOLD,
    MOTOR_RETRACT,
    FrameError,
    LineSplitter,
    parse_line,
)

# Within 100 ms of its host's death the motor holds (the host's own watchdog is 100 ms too):
# a host that misses five heartbeats in a row is hung, and its intents would be stale anyway.
HEARTBEAT_TIMEOUT_US = 100_000
_DRIVES: dict[int, MotorDrive] = {
    MOTOR_HOLD: "hold",
    MOTOR_EXTEND: "extend",
    MOTOR_RETRACT: "retract",
}
MODE_OF_DRIVE: dict[MotorDrive, int] = {drive: mode for mode, drive in _DRIVES.items()}


@dataclass(frozen=True)
class FirmwareStatus:
    """What the ``S`` frame reports: the motor's mode, whether host commands are in force,
    and the bad downlink lines since boot."""

    mode: int
    host_link: bool
    rx_errors: int


class Firmware:
    """One microcontroller. ``receive`` what the host sent, set the ``button``, then ask
    ``drive`` what the motor does now."""

    def __init__(self, *, heartbeat_timeout_us: int = HEARTBEAT_TIMEOUT_US) -> None:
        if heartbeat_timeout_us <= 0:
            raise ValueError(f"heartbeat_timeout_us must be positive, got {heartbeat_timeout_us}")
        self.heartbeat_timeout_us = heartbeat_timeout_us
        self.button_pressed = False
        self.rx_errors = 0
        self.errors_by_reason: Counter[str] = Counter()
        self.commands_received = 0
        self._splitter = LineSplitter()
        self._order = FrameOrder()
        self._commanded: MotorDrive = "hold"
        self._last_command_us: int | None = None

    def receive(self, data: bytes, now_us: int) -> list[FrameError]:
        """Take the bytes the host sent (any chunking); the errors they held, counted."""
        errors: list[FrameError] = []
        for item in self._splitter.feed(data):
            try:
                if isinstance(item, FrameError):
                    raise item
                frame = parse_line(item, "down")
                if frame is None:
                    continue
                if frame.frame_type == "B":  # a host (re)connected: its numbering restarts
                    self._order.reset()
                    continue
                self._order.check(frame)  # lost commands are fine: the next one counts
            except FrameError as error:
                errors.append(error)
                continue
            self._commanded = _DRIVES[int(frame.values[0])]
            self._last_command_us = now_us
            self.commands_received += 1
        self.rx_errors += len(errors)
        self.errors_by_reason.update(error.reason for error in errors)
        return errors

    def host_link(self, now_us: int) -> bool:
        """Whether a host command arrived within the heartbeat timeout."""
        last = self._last_command_us
        return last is not None and now_us - last <= self.heartbeat_timeout_us

    def drive(self, now_us: int) -> MotorDrive:
        if self.button_pressed:
            return "retract"
        if not self.host_link(now_us):
            return "hold"
        return self._commanded

    def status(self, now_us: int) -> FirmwareStatus:
        return FirmwareStatus(
            MODE_OF_DRIVE[self.drive(now_us)], self.host_link(now_us), self.rx_errors
        )
