"""A motor driver for the orthosis's serial line (docs/serial-protocol.md): the bridge's
decisions go down as ``C`` frames, repeated as the heartbeat the firmware's timeout needs.

The line has one reader, the gateway, so the encoder reaches this driver over the bus
(``observe`` each ``sensors/motor`` sample). A port that disappears (unplugged) makes the
motor's state unknown (``connected`` is False) until it is reopened; the driver keeps trying
every ``REOPEN_INTERVAL_NS`` and, once back, announces itself (``B``) and re-sends the mode
in force. Meanwhile the firmware holds the motor on its own timeout.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable

from orthosis.intents import MotorCommand
from orthosis_services.motor_bridge.motor_driver import MotorReading
from orthosis_services.serial_link.frames import (
    MOTOR_EXTEND,
    MOTOR_HOLD,
    MOTOR_RETRACT,
    PROTOCOL_VERSION,
    SEQ_MODULUS,
    encode_frame,
)
from orthosis_services.serial_link.serial_port import PortGoneError, SerialPort

logger = logging.getLogger(__name__)

# The firmware's timeout is 100 ms by default: five heartbeats per timeout ride out a lost
# frame or a busy host without the motor stopping.
HEARTBEAT_INTERVAL_NS = 20_000_000
REOPEN_INTERVAL_NS = 500_000_000
HOST_ID = "orthosis-motor-bridge"

PortOpener = Callable[[], SerialPort]


class SerialMotorDriver:
    """A ``MotorDriver`` writing to one serial port. Calls come from the bridge's thread."""

    def __init__(self, open_port: PortOpener, *, start_ns: int, description: str) -> None:
        self.description = description
        self._open_port = open_port
        self._port: SerialPort | None = None
        self._mode = MOTOR_HOLD
        self._seq = 0
        self._last_sent_ns: int | None = None
        self._next_open_ns = start_ns
        self._reading = MotorReading(0.0, 0.0)
        self._last_sample: tuple[int, float] | None = None  # (sensor time ns, counts)
        self.frames_sent = 0
        self.write_failures = 0
        self._now_ns = start_ns
        self._try_open(start_ns)

    @property
    def connected(self) -> bool:
        """Whether the port is open: if not, what the motor does is unknown."""
        return self._port is not None

    def command(self, command: MotorCommand) -> None:
        mode = MOTOR_RETRACT if command == MotorCommand.RETRACT_TENDON else MOTOR_EXTEND
        self._set(mode)

    def hold(self) -> None:
        self._set(MOTOR_HOLD)

    def read(self) -> MotorReading:
        return self._reading

    def observe(self, sensor_time_ns: int, position_counts: float) -> None:
        """An encoder sample from the bus; the velocity is its slope since the previous one."""
        previous = self._last_sample
        velocity = self._reading.velocity_counts_per_s
        if previous is not None and sensor_time_ns > previous[0]:
            velocity = (position_counts - previous[1]) * 1e9 / (sensor_time_ns - previous[0])
        self._last_sample = (sensor_time_ns, position_counts)
        self._reading = MotorReading(position_counts, velocity)

    def update(self, now_ns: int) -> None:
        self._now_ns = now_ns
        if self._port is None:
            if now_ns >= self._next_open_ns:
                self._try_open(now_ns)
            return
        last = self._last_sent_ns
        if last is None or now_ns - last >= HEARTBEAT_INTERVAL_NS:
            self._send(now_ns)

    def close(self) -> None:
        if self._port is not None:
            self._port.close()
            self._port = None

    def _set(self, mode: int) -> None:
        self._mode = mode
        if self._port is not None:
            self._send(self._now_ns)  # at once, not at the next heartbeat

    def _try_open(self, now_ns: int) -> None:
        self._next_open_ns = now_ns + REOPEN_INTERVAL_NS
        try:
            port = self._open_port()
        except OSError as error:
            logger.debug("%s: cannot open yet: %s", self.description, error)
            return
        self._port = port
        self._seq = 0
        self._write(encode_frame("B", 0, self._time_us(now_ns), (HOST_ID, PROTOCOL_VERSION)))
        if self._port is not None:
            self._send(now_ns)

    def _send(self, now_ns: int) -> None:
        frame = encode_frame("C", self._seq % SEQ_MODULUS, self._time_us(now_ns), (self._mode,))
        self._seq += 1
        self._last_sent_ns = now_ns
        self._write(frame)

    def _write(self, frame: bytes) -> None:
        assert self._port is not None
        try:
            self._port.write(frame)
            self.frames_sent += 1
        except TimeoutError:
            self.write_failures += 1  # the device is not reading: the next heartbeat retries
        except PortGoneError as error:
            self.write_failures += 1
            logger.warning("%s: port lost: %s", self.description, error)
            self._port.close()
            self._port = None
            self._last_sent_ns = None

    @staticmethod
    def _time_us(now_ns: int) -> int:
        return max(now_ns, 0) // 1_000


def serial_port_opener(path: str, baud: int) -> PortOpener:
    def open_port() -> SerialPort:
        if not os.path.exists(path):  # unplugged: no need to ask pyserial
            raise OSError(f"{path} does not exist")
        return SerialPort(path, baud)

    return open_port
