"""The serial ports the host opens, through pyserial (Linux, macOS and Windows alike): raw
8N1 at a baud rate, reads that return what arrived within a timeout, writes that never block
for long, and a clear difference between "nothing yet" and "the port is gone" (unplugged,
the pty's other end closed) so that callers can hold safe and reconnect.

A path that is a regular file (a captured session) is read as it is: pyserial cannot
configure a file, and a capture needs no line settings.
"""

from __future__ import annotations

import contextlib
import os
import stat
import time
from typing import Protocol

import serial

WRITE_TIMEOUT_S = 0.05  # a device that stops reading must not stall the bridge's loop
# Opening a port that another process holds (the motor bridge writes without reading) can
# find seconds of old frames queued in the kernel, more than a flush reaches. A reader that
# wants the present reads them away until the line pauses, as a device does between ticks.
BACKLOG_QUIET_S = 0.005
BACKLOG_MAX_S = 2.0


class PortGoneError(OSError):
    """The port disappeared or hung up; ``text`` says how."""


class ByteStream(Protocol):
    """A transport from the device: a serial port, a pty, a pipe, a capture file."""

    def read_some(self, timeout_s: float) -> bytes | None:
        """Bytes that arrived (``b""`` when none did within ``timeout_s``), None at the end
        of the stream (the writer closed, the port hung up)."""

    def close(self) -> None: ...


class SerialPort:
    """One open serial port (or pty). Reads and writes from one thread each at most."""

    def __init__(self, path: str, baud: int, *, discard_pending_input: bool = False) -> None:
        """``discard_pending_input``: drop what the device sent before the port was opened
        (the reader's choice; a writer sharing the port must not, it would drop the
        reader's bytes)."""
        self.path = path
        try:
            # exclusive=False: the gateway reads the line the motor bridge writes to, each
            # through its own handle (Windows opens a COM port once: docs/serial-protocol.md).
            self._port = serial.Serial(
                path, baud, timeout=0, write_timeout=WRITE_TIMEOUT_S, exclusive=False
            )
        except (serial.SerialException, ValueError) as error:
            raise OSError(f"cannot open serial port {path}: {error}") from None
        if discard_pending_input:
            self._discard_backlog()

    def _discard_backlog(self) -> None:
        deadline = time.monotonic() + BACKLOG_MAX_S
        try:
            self._port.reset_input_buffer()
            self._port.timeout = BACKLOG_QUIET_S
            while time.monotonic() < deadline and self._port.read(max(self._port.in_waiting, 1)):
                pass
        except (serial.SerialException, OSError):
            pass  # a port that is already gone: the first read says so

    def read_some(self, timeout_s: float) -> bytes | None:
        try:
            self._port.timeout = timeout_s
            data: bytes = self._port.read(1)  # waits up to timeout_s for the first byte
            if data:
                data += self._port.read(self._port.in_waiting)
        except (serial.SerialException, OSError):
            return None  # pyserial: "device reports readiness to read but returned no data"
        return data

    def write(self, data: bytes) -> None:
        """Send ``data``; ``PortGoneError`` when the port is gone, ``TimeoutError`` when the
        device did not take it within ``WRITE_TIMEOUT_S`` (the data may be partly sent)."""
        try:
            self._port.write(data)
        except serial.SerialTimeoutException:
            raise TimeoutError(f"{self.path}: write timed out") from None
        except (serial.SerialException, OSError) as error:
            raise PortGoneError(f"{self.path}: {error}") from None

    def close(self) -> None:
        with contextlib.suppress(serial.SerialException, OSError):
            self._port.close()


class CaptureFile:
    """A ``ByteStream`` over a captured session in a regular file: read to its end."""

    def __init__(self, path: str) -> None:
        self.path = path
        self._file = open(path, "rb")  # noqa: SIM115  # owned until close()

    def read_some(self, timeout_s: float) -> bytes | None:
        return self._file.read(4096) or None

    def close(self) -> None:
        self._file.close()


def is_capture_file(path: str) -> bool:
    """Whether ``path`` is a regular file (read as a capture) rather than a device."""
    try:
        return stat.S_ISREG(os.stat(path).st_mode)
    except OSError:
        return False


def open_stream(path: str, baud: int) -> SerialPort | CaptureFile:
    """``path`` opened for reading: a capture file as it is, anything else as a serial port
    from what arrives after opening. Raises ``OSError`` naming the path."""
    if is_capture_file(path):
        return CaptureFile(path)
    return SerialPort(path, baud, discard_pending_input=True)
