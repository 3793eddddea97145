"""Hardware over a serial line: the byte-stream interface a transport implements, a serial
port opened raw with ``termios`` (no extra dependency), and the source that turns the line
protocol of ``serial_protocol`` into readings — never crashing on what the line carries."""

from __future__ import annotations

import errno
import logging
import os
import select
import termios
import threading
import tty
from collections.abc import Iterator
from typing import Protocol

from orthosis.features.feature_stage import EmgKind
from orthosis.wire.keys import Modality
from orthosis_services.gateway.serial_protocol import (
    SEQ_MODULUS,
    Frame,
    FrameError,
    LineSplitter,
    parse_line,
)
from orthosis_services.gateway.sources import (
    EmgReading,
    Reading,
    ScalarReading,
    SourceReport,
)

logger = logging.getLogger(__name__)

READ_TIMEOUT_S = 0.1  # how soon a blocked read notices a stop
_SCALAR_MODALITIES = {"M": Modality.MOTOR, "J": Modality.IMU, "P": Modality.PRESSURE}


class ByteStream(Protocol):
    """A transport from the device: a serial port, a pty, a pipe, a socket, a capture file."""

    def read_some(self, timeout_s: float) -> bytes | None:
        """Bytes that arrived (``b""`` when none did within ``timeout_s``), None at the end
        of the stream (the writer closed, the port hung up)."""

    def close(self) -> None: ...


class FileDescriptorStream:
    """A ``ByteStream`` over a readable file descriptor, which it owns and closes."""

    def __init__(self, fd: int) -> None:
        self.fd = fd

    def read_some(self, timeout_s: float) -> bytes | None:
        ready, _, _ = select.select([self.fd], [], [], timeout_s)
        if not ready:
            return b""
        try:
            data = os.read(self.fd, 4096)
        except OSError as error:
            if error.errno == errno.EIO:  # a pty or USB serial adapter hung up
                return None
            raise
        return data or None

    def close(self) -> None:
        os.close(self.fd)


def open_serial_port(path: str, baud: int) -> FileDescriptorStream:
    """Open ``path`` for reading; a terminal device is set raw (8N1, no echo, no line
    editing) at ``baud`` — any other file (a capture) is read as it is. Raises ``OSError``."""
    speed = getattr(termios, f"B{baud}", None)
    if speed is None:
        raise OSError(errno.EINVAL, f"baud rate {baud} is not supported by termios")
    fd = os.open(path, os.O_RDONLY | os.O_NOCTTY)
    try:
        if os.isatty(fd):
            tty.setraw(fd, termios.TCSANOW)  # TCSANOW: keep what already arrived
            attributes = termios.tcgetattr(fd)
            attributes[2] |= termios.CLOCAL | termios.CREAD  # ignore modem lines, receive
            attributes[4] = attributes[5] = speed
            termios.tcsetattr(fd, termios.TCSANOW, attributes)
    except termios.error as error:
        os.close(fd)
        raise OSError(errno.EIO, f"cannot configure {path}: {error}") from None
    except OSError:
        os.close(fd)
        raise
    return FileDescriptorStream(fd)


class _TypeState:
    """Sequence and clock of one frame type since the last boot frame."""

    def __init__(self) -> None:
        self.seq: int | None = None
        self.time_us: int | None = None


class SerialLineSource:
    """Readings from a microcontroller speaking the line protocol over ``stream``.

    Every problem is reported through ``SourceReport.problem`` under its reason (malformed
    lines, ``frames_lost`` once per gap in SEQ, ``out_of_order_seq``,
    ``time_went_backwards``) and the line is dropped; ``problems`` counts them (gaps by the
    frames lost); a B (boot) frame resets sequences and clocks and is reported as
    a ``device_boot`` notice. The stream's end ends the source.
    """

    live = True

    def __init__(self, stream: ByteStream, *, description: str = "serial line") -> None:
        self._stream = stream
        self.description = description
        self.problems: dict[str, int] = {}
        self._types: dict[str, _TypeState] = {}

    def readings(self, stop: threading.Event, report: SourceReport) -> Iterator[Reading]:
        splitter = LineSplitter()
        while not stop.is_set():
            data = self._stream.read_some(READ_TIMEOUT_S)
            if data is None:
                return
            for item in splitter.feed(data):
                try:
                    if isinstance(item, FrameError):
                        raise item
                    frame = parse_line(item)
                    reading = None if frame is None else self._accept(frame, report)
                except FrameError as error:
                    self._problem(report, error.reason, error.text)
                    continue
                if reading is not None:
                    yield reading

    def close(self) -> None:
        self._stream.close()

    def _problem(self, report: SourceReport, reason: str, text: str, count: int = 1) -> None:
        # ``problems`` counts frames; the report counts occurrences (one gap is one event).
        self.problems[reason] = self.problems.get(reason, 0) + count
        report.problem(reason, text)

    def _accept(self, frame: Frame, report: SourceReport) -> Reading | None:
        if frame.frame_type == "B":
            self._types.clear()
            report.notice("device_boot", f"device booted, firmware {frame.firmware}")
            return None
        state = self._types.setdefault(frame.frame_type, _TypeState())
        if state.seq is not None:
            ahead = (frame.seq - state.seq) % SEQ_MODULUS
            if ahead == 0 or ahead >= SEQ_MODULUS // 2:
                raise FrameError(
                    "out_of_order_seq",
                    f"{frame.frame_type} frame seq {frame.seq} after seq {state.seq}",
                )
            if ahead > 1:
                self._problem(
                    report,
                    "frames_lost",
                    f"{ahead - 1} {frame.frame_type} frame(s) lost before seq {frame.seq}",
                    ahead - 1,
                )
        if state.time_us is not None:
            strictly = frame.frame_type in ("E", "R")  # the EMG clock drives the ticks
            if frame.time_us < state.time_us or (strictly and frame.time_us == state.time_us):
                state.seq = frame.seq  # the frame arrived; only its time is unusable
                raise FrameError(
                    "time_went_backwards",
                    f"{frame.frame_type} frame seq {frame.seq} at {frame.time_us} us does not "
                    f"advance past {state.time_us} us",
                )
        state.seq, state.time_us = frame.seq, frame.time_us
        time_ns = frame.sensor_time_ns
        if frame.frame_type in ("E", "R"):
            kind: EmgKind = "envelope" if frame.frame_type == "E" else "raw"
            return EmgReading(time_ns, kind, frame.values)
        return ScalarReading(time_ns, _SCALAR_MODALITIES[frame.frame_type], frame.values[0])
