"""The gateway's serial line protocol in process: CRC and frames round trip, bad lines get a
reason, overlong lines are skipped, and the serial source turns a device's lines (from a
capture file) into readings and counted problems."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from orthosis.wire.keys import Modality
from orthosis_services.gateway.serial_source import SerialLineSource
from orthosis_services.gateway.sources import DeviceReading, EmgReading, ScalarReading
from orthosis_services.serial_link.frames import (
    FrameError,
    LineSplitter,
    crc16,
    encode_frame,
    parse_line,
)
from orthosis_services.serial_link.serial_port import open_stream
from tests.unit.serial_frames import serial_script

MS = 1_000_000


def test_crc_and_frames_round_trip() -> None:
    assert crc16(b"123456789") == 0x29B1  # the CRC-16/CCITT-FALSE check value
    frame = parse_line(encode_frame("M", 7, 1_500, (2710.5,)).rstrip(b"\n"))
    assert frame is not None
    assert (frame.frame_type, frame.seq, frame.sensor_time_ns, frame.values) == (
        "M", 7, 1_500_000, (2710.5,),
    )  # fmt: skip
    assert parse_line(b"# firmware debug output") is None
    assert parse_line(b"") is None
    cases = {
        b"$M,1,2,3*0000": "bad_checksum",
        b"hello": "bad_framing",
        b"$M,1,2,3*zz": "bad_framing",
        "$M,1,2,3*0000é".encode(): "not_ascii",
        encode_frame("M", 1, 2, (3, 4)).rstrip(): "wrong_field_count",
        encode_frame("M", 1, 2, ("nan",)).rstrip(): "bad_field",
        encode_frame("M", 1, 2, ("1e3",)).rstrip(): "bad_field",
        encode_frame("R", 1, 2, (0, 0, 0, 0, 0, 0, 0, 300)).rstrip(): "bad_field",
        encode_frame("B", 1, 2, ("bad id!",)).rstrip(): "bad_field",
    }
    body = b"X,1,2,3"
    cases[b"$" + body + f"*{crc16(body):04X}".encode()] = "unknown_type"
    for line, reason in cases.items():
        with pytest.raises(FrameError) as error:
            parse_line(line)
        assert error.value.reason == reason, line


def test_line_splitter_skips_an_overlong_line_and_resynchronises() -> None:
    splitter = LineSplitter(max_bytes=32)
    out = splitter.feed(b"#ok\n" + b"x" * 40)
    out += splitter.feed(b"y" * 40 + b"\n#next\r\n")
    kinds = [item.reason if isinstance(item, FrameError) else item for item in out]
    assert kinds == [b"#ok", "line_too_long", b"#next\r"]


class RecordingReport:
    """A ``SourceReport`` that keeps what it is told."""

    def __init__(self) -> None:
        self.problems: list[tuple[str, int]] = []
        self.notices: list[str] = []

    def problem(self, reason: str, text: str, *, count: int = 1) -> None:
        self.problems.append((reason, count))

    def notice(self, kind: str, text: str, *, severity: str = "info") -> None:
        self.notices.append(kind)


def test_the_serial_source_over_a_capture_file(tmp_path: Path) -> None:
    lines, problems = serial_script()
    capture = tmp_path / "capture.txt"
    capture.write_bytes(b"".join(lines))
    source = SerialLineSource(open_stream(str(capture), 115_200))
    report = RecordingReport()
    readings: list[DeviceReading] = list(source.readings(threading.Event(), report))
    source.close()
    assert report.problems == problems
    assert source.problems["frames_lost"] == 3
    assert report.notices == ["device_boot"]
    emg = [r for r in readings if isinstance(r, EmgReading)]
    assert [r.sensor_time_ns for r in emg] == [0, 20 * MS, 40 * MS, 60 * MS]
    assert emg[0].emg == tuple(float(20 + c) for c in range(8))
    scalars = [
        (r.modality, r.sensor_time_ns, r.value) for r in readings if isinstance(r, ScalarReading)
    ]
    assert scalars == [
        (Modality.MOTOR, 0, -28.0), (Modality.IMU, 10 * MS, 0.75),
        (Modality.PRESSURE, 10 * MS, 0.3), (Modality.MOTOR, 40 * MS, 1_000.0),
    ]  # fmt: skip
