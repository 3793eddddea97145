"""Hardware over a serial line: the source that turns the device's uplink frames
(``orthosis_services.serial_link.frames``) into readings, never crashing on what the line
carries, and reconnecting when a port that disappeared (unplugged) comes back."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator

from orthosis.features.feature_stage import EmgKind
from orthosis.wire.keys import Modality
from orthosis_services.gateway.sources import (
    ButtonReading,
    DeviceReading,
    EmgReading,
    ScalarReading,
    SourceReport,
)
from orthosis_services.serial_link.frame_order import FrameOrder
from orthosis_services.serial_link.frames import (
    PROTOCOL_VERSION,
    Frame,
    FrameError,
    LineSplitter,
    parse_line,
)
from orthosis_services.serial_link.serial_port import ByteStream

logger = logging.getLogger(__name__)

READ_TIMEOUT_S = 0.1  # how soon a blocked read notices a stop
RECONNECT_INTERVAL_S = 0.5
_SCALAR_MODALITIES = {"M": Modality.MOTOR, "J": Modality.IMU, "P": Modality.PRESSURE}
_MOTOR_MODES = {0: "hold", 1: "extend", 2: "retract"}
# The button's state is passed on at every change and repeated this often, so that a motor
# bridge that restarted while it was held learns it (a repeat changes nothing in a bridge).
BUTTON_REPEAT_NS = 1_000_000_000

Opener = Callable[[], ByteStream]
"""Opens the port again (raises ``OSError`` while it is absent); None: never reconnect."""


class SerialLineSource:
    """Readings from a microcontroller speaking the serial protocol over ``stream``.

    Every problem is reported through ``SourceReport.problem`` under its reason (malformed
    lines, ``frames_lost`` once per gap in SEQ, ``out_of_order_seq``,
    ``time_went_backwards``, ``device_rx_errors`` when the firmware counts bad downlink
    lines) and the line is dropped; ``problems`` counts them (gaps by the frames lost).

    Frames: ``I`` (two IMUs) becomes the joint angle, finger minus back of the hand; ``K``
    a ``ButtonReading`` when the button changes, and once a second as it stays; ``S``
    (status) a warning notice when the firmware starts holding the motor for want of host
    commands, and an info notice when commands are back; ``B`` (boot) resets sequences and
    clocks, as a ``device_boot`` notice.

    The stream's end ends the source, unless ``reopen`` is given: then the port is reported
    lost (an error notice), reopened every ``RECONNECT_INTERVAL_S`` until it is back or
    ``stop`` is set, and reported restored.
    """

    live = True

    def __init__(
        self,
        stream: ByteStream,
        *,
        description: str = "serial line",
        reopen: Opener | None = None,
    ) -> None:
        self._stream: ByteStream | None = stream
        self._reopen = reopen
        self.description = description
        self.problems: dict[str, int] = {}
        self._order = FrameOrder()
        self._button: bool | None = None
        self._button_sent_ns: int | None = None
        self._firmware_link: bool | None = None
        self._device_rx_errors = 0

    def readings(self, stop: threading.Event, report: SourceReport) -> Iterator[DeviceReading]:
        splitter = LineSplitter()
        while not stop.is_set():
            stream = self._stream
            if stream is None:
                if not self._reconnect(stop, report):
                    return
                splitter = LineSplitter()  # a partial line from before is not finished
                continue
            data = stream.read_some(READ_TIMEOUT_S)
            if data is None:
                if self._reopen is None:
                    return
                self._lost(stream, report)
                continue
            for item in splitter.feed(data):
                try:
                    if isinstance(item, FrameError):
                        raise item
                    frame = parse_line(item, "up")
                    reading = None if frame is None else self._accept(frame, report)
                except FrameError as error:
                    self._problem(report, error.reason, error.text)
                    continue
                if reading is not None:
                    yield reading

    def close(self) -> None:
        if self._stream is not None:
            self._stream.close()
            self._stream = None

    def _lost(self, stream: ByteStream, report: SourceReport) -> None:
        stream.close()
        self._stream = None
        report.notice(
            "serial_port_lost",
            f"{self.description} is gone (unplugged?): no sensor data until it returns",
            severity="error",
        )

    def _reconnect(self, stop: threading.Event, report: SourceReport) -> bool:
        assert self._reopen is not None
        while not stop.wait(RECONNECT_INTERVAL_S):
            try:
                self._stream = self._reopen()
            except OSError as error:
                logger.debug("%s still absent: %s", self.description, error)
                continue
            # The device may have rebooted meanwhile; if not, its numbering simply goes on.
            self._forget_line_state()
            report.notice("serial_port_restored", f"{self.description} is back")
            return True
        return False

    def _forget_line_state(self) -> None:
        """What the line told of the device before a boot or a reconnection: its frame order,
        its button (so the next state is sent at once) and its host link."""
        self._order.reset()
        self._button = self._firmware_link = self._button_sent_ns = None

    def _problem(self, report: SourceReport, reason: str, text: str, count: int = 1) -> None:
        # ``problems`` counts frames; the report counts occurrences (one gap is one event).
        self.problems[reason] = self.problems.get(reason, 0) + count
        report.problem(reason, text)

    def _accept(self, frame: Frame, report: SourceReport) -> DeviceReading | None:
        if frame.frame_type == "B":
            self._forget_line_state()
            self._device_rx_errors = 0
            report.notice(
                "device_boot",
                f"device booted, firmware {frame.firmware}, protocol {frame.protocol}",
            )
            if frame.protocol is not None and frame.protocol > PROTOCOL_VERSION:
                report.notice(
                    "device_protocol_newer",
                    f"the device speaks protocol {frame.protocol}, this host "
                    f"{PROTOCOL_VERSION}: frames it adds are counted as unknown_type",
                    severity="warning",
                )
            return None
        lost = self._order.check(frame)
        if lost:
            self._problem(
                report,
                "frames_lost",
                f"{lost} {frame.frame_type} frame(s) lost before seq {frame.seq}",
                lost,
            )
        time_ns = frame.sensor_time_ns
        if frame.frame_type in ("E", "R"):
            kind: EmgKind = "envelope" if frame.frame_type == "E" else "raw"
            return EmgReading(time_ns, kind, frame.values)
        if frame.frame_type == "I":
            finger, hand = frame.values
            return ScalarReading(time_ns, Modality.IMU, finger - hand)
        if frame.frame_type == "K":
            pressed = frame.values[0] == 1
            last = self._button_sent_ns
            due = last is None or time_ns - last >= BUTTON_REPEAT_NS
            if pressed == self._button and not due:
                return None  # the device's 100 ms repeat: passed on once a second
            self._button, self._button_sent_ns = pressed, time_ns
            return ButtonReading(time_ns, pressed)
        if frame.frame_type == "S":
            self._status(frame, report)
            return None
        return ScalarReading(time_ns, _SCALAR_MODALITIES[frame.frame_type], frame.values[0])

    def _status(self, frame: Frame, report: SourceReport) -> None:
        mode, link, rx_errors = (int(value) for value in frame.values)
        if rx_errors > self._device_rx_errors:
            count = rx_errors - self._device_rx_errors
            self._problem(
                report,
                "device_rx_errors",
                f"the device rejected {count} downlink line(s) ({rx_errors} since boot)",
                count,
            )
        self._device_rx_errors = rx_errors
        commanded = link == 1
        if commanded != self._firmware_link:
            if not commanded:
                report.notice(
                    "firmware_holds_motor",
                    "the device's firmware holds the motor: no host command within its "
                    f"timeout (motor {_MOTOR_MODES.get(mode, mode)})",
                    severity="warning",
                )
            elif self._firmware_link is not None:
                report.notice("firmware_follows_host", "the device follows host commands again")
        self._firmware_link = commanded
