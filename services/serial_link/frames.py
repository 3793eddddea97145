"""The orthosis's serial line protocol, version 2 (docs/serial-protocol.md): ASCII frames
``$TYPE,SEQ,TIME_US[,FIELD...]*CRC`` one per line, checked with CRC-16/CCITT, in both
directions: sensor frames, the button and the firmware's status up; motor commands (which
are also the heartbeat) down.

Pure: bytes in, frames or ``FrameError`` out. ``LineSplitter`` cuts a byte stream into lines
with a length limit, ``parse_line`` validates one line of one direction, ``encode_frame`` is
the reference encoder (the emulator, the motor driver, tests, firmware authors).
"""

from __future__ import annotations

import binascii
import re
from dataclasses import dataclass
from typing import Literal

FrameType = Literal["E", "R", "M", "J", "I", "P", "K", "S", "B", "C"]
Direction = Literal["up", "down"]  # up: device → host; down: host → device

PROTOCOL_VERSION = 2
MAX_LINE_BYTES = 255
SEQ_MODULUS = 2**32
MAX_TIME_US = 2**63 // 1_000  # sensor time in ns must fit an int64

#: Number of data fields of each frame type, per direction. B (boot) carries the firmware
#: identifier and, from version 2, the protocol version (a version-1 B has only the first).
UPLINK_FIELDS: dict[str, tuple[int, ...]] = {
    "E": (8,), "R": (8,), "M": (1,), "J": (1,), "I": (2,), "P": (1,), "K": (1,), "S": (3,),
    "B": (1, 2),
}  # fmt: skip
#: Down, B (host connect) carries the host's identifier and protocol version.
DOWNLINK_FIELDS: dict[str, tuple[int, ...]] = {"C": (1,), "B": (2,)}
FIELDS: dict[Direction, dict[str, tuple[int, ...]]] = {
    "up": UPLINK_FIELDS,
    "down": DOWNLINK_FIELDS,
}

#: Motor modes, in ``C`` (what the host commands) and ``S`` (what the motor does).
MOTOR_HOLD, MOTOR_EXTEND, MOTOR_RETRACT = 0, 1, 2
#: Fields that must be one of a few integers: (type, field index from 1) → allowed values.
_CODES: dict[tuple[str, int], frozenset[int]] = {
    ("K", 1): frozenset({0, 1}),
    ("S", 1): frozenset({MOTOR_HOLD, MOTOR_EXTEND, MOTOR_RETRACT}),
    ("S", 2): frozenset({0, 1}),
    ("C", 1): frozenset({MOTOR_HOLD, MOTOR_EXTEND, MOTOR_RETRACT}),
}

_NUMBER = re.compile(r"^-?[0-9]{1,12}(\.[0-9]{1,9})?$")
_UNSIGNED = re.compile(r"^[0-9]{1,19}$")
_FIRMWARE = re.compile(r"^[A-Za-z0-9._-]{1,32}$")
_CRC = re.compile(r"^[0-9A-Fa-f]{4}$")


class FrameError(ValueError):
    """A line that is not a valid frame; ``reason`` is one of the documented error reasons."""

    def __init__(self, reason: str, text: str) -> None:
        super().__init__(text)
        self.reason = reason
        self.text = text


@dataclass(frozen=True)
class Frame:
    """One valid frame. ``values`` are the numeric fields (empty for B); ``firmware`` and
    ``protocol`` only for B (``protocol`` 1 for a B without the field)."""

    frame_type: FrameType
    seq: int
    time_us: int
    values: tuple[float, ...] = ()
    firmware: str | None = None
    protocol: int | None = None

    @property
    def sensor_time_ns(self) -> int:
        return self.time_us * 1_000


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: polynomial 0x1021, initial 0xFFFF, no reflection, no final XOR."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(
    frame_type: FrameType, seq: int, time_us: int, fields: tuple[float | int | str, ...]
) -> bytes:
    """A line (with ``\\n``) as the firmware sends it."""
    body = ",".join([frame_type, str(seq), str(time_us), *(str(field) for field in fields)])
    return f"${body}*{crc16(body.encode()):04X}\n".encode()


def parse_line(line: bytes, direction: Direction = "up") -> Frame | None:
    """A frame of ``direction``, None for a comment (``#...``) or an empty line, or
    ``FrameError`` (a frame of the other direction is an ``unknown_type``).

    ``line`` excludes the ``\\n``; a trailing ``\\r`` is allowed.
    """
    if line.endswith(b"\r"):
        line = line[:-1]
    if not line or line.startswith(b"#"):
        return None
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        raise FrameError("not_ascii", f"line holds non-ASCII bytes: {line[:40]!r}") from None
    star = text.rfind("*")
    if not text.startswith("$") or star < 0:
        raise FrameError("bad_framing", f"expected $...*CRC, got {text[:40]!r}")
    body, checksum = text[1:star], text[star + 1 :]
    if not _CRC.match(checksum):
        raise FrameError("bad_framing", f"checksum {checksum[:8]!r} is not 4 hex digits")
    if int(checksum, 16) != crc16(body.encode()):
        raise FrameError(
            "bad_checksum", f"checksum {checksum} != computed {crc16(body.encode()):04X}"
        )
    parts = body.split(",")
    frame_type = parts[0]
    counts = FIELDS[direction].get(frame_type)
    if counts is None:
        raise FrameError(
            "unknown_type", f"unknown frame type {frame_type[:8]!r} for direction {direction}"
        )
    if len(parts) - 3 not in counts:
        expected = " or ".join(str(count) for count in counts)
        raise FrameError(
            "wrong_field_count",
            f"{frame_type} frame has {len(parts) - 3} data fields, expected {expected}",
        )
    seq, time_us = (
        _unsigned("SEQ", parts[1], SEQ_MODULUS),
        _unsigned("TIME_US", parts[2], MAX_TIME_US),
    )
    if frame_type == "B":
        if not _FIRMWARE.match(parts[3]):
            raise FrameError("bad_field", f"firmware identifier {parts[3][:40]!r} is invalid")
        protocol = _unsigned("protocol version", parts[4], 1_000) if len(parts) > 4 else 1
        return Frame("B", seq, time_us, firmware=parts[3], protocol=protocol)
    values = tuple(_number(index, field) for index, field in enumerate(parts[3:], start=1))
    if frame_type == "R" and not all(-128 <= v <= 127 and v == int(v) for v in values):
        raise FrameError("bad_field", f"raw EMG {values} is not int8")
    for index, value in enumerate(values, start=1):
        allowed = _CODES.get((frame_type, index))
        if allowed is not None and value not in allowed:
            raise FrameError(
                "bad_field",
                f"{frame_type} field {index} is {value:g}, expected one of {sorted(allowed)}",
            )
    if frame_type == "S" and (values[2] < 0 or values[2] != int(values[2])):
        raise FrameError("bad_field", f"S error count {values[2]:g} is not a count")
    return Frame(frame_type, seq, time_us, values)  # type: ignore[arg-type]  # checked above


def _unsigned(name: str, field: str, limit: int) -> int:
    if not _UNSIGNED.match(field) or int(field) >= limit:
        raise FrameError("bad_field", f"{name} {field[:24]!r} is not an integer in 0..{limit - 1}")
    return int(field)


def _number(index: int, field: str) -> float:
    # A strict decimal syntax: no exponent, no nan/inf, no spaces — a firmware printf of a
    # fixed-point value, nothing a corrupted line is likely to mimic.
    if not _NUMBER.match(field):
        raise FrameError("bad_field", f"field {index} {field[:24]!r} is not a decimal number")
    return float(field)


class LineSplitter:
    """Cuts a byte stream into lines at ``\\n``. A line longer than ``max_bytes`` is cut off:
    it is reported once as too long and everything up to the next ``\\n`` is skipped, so
    the stream resynchronises on the next line."""

    def __init__(self, max_bytes: int = MAX_LINE_BYTES) -> None:
        self._max_bytes = max_bytes
        self._buffer = bytearray()
        self._skipping = False

    def feed(self, data: bytes) -> list[bytes | FrameError]:
        out: list[bytes | FrameError] = []
        self._buffer += data
        while True:
            end = self._buffer.find(b"\n")
            if end < 0:
                if len(self._buffer) > self._max_bytes:
                    if not self._skipping:
                        out.append(self._too_long())
                    self._skipping = True
                    self._buffer.clear()
                return out
            line = bytes(self._buffer[:end])
            del self._buffer[: end + 1]
            if self._skipping:
                self._skipping = False
            elif len(line.rstrip(b"\r")) > self._max_bytes:
                out.append(self._too_long())
            else:
                out.append(line)

    def _too_long(self) -> FrameError:
        return FrameError("line_too_long", f"line longer than {self._max_bytes} bytes skipped")
