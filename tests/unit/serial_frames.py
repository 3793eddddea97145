"""What a device sends over its serial line in the gateway's tests: good, bad and odd lines,
and the problems they must cause."""

from __future__ import annotations

from orthosis_services.serial_link.frames import encode_frame


def emg_frame(seq: int, time_us: int, base: int = 20) -> bytes:
    return encode_frame("E", seq, time_us, tuple(base + c for c in range(8)))


def serial_script() -> tuple[list[bytes], list[tuple[str, int]]]:
    """Lines a device sends (good, bad and odd) and the problems they must cause."""
    lines = [
        encode_frame("B", 0, 0, ("fw-1.2",)),
        encode_frame("M", 0, 0, (-28,)),
        emg_frame(0, 0),
        b"# calibrating\r\n",
        encode_frame("J", 0, 10_000, (0.75,)),
        encode_frame("P", 0, 10_000, (0.3,)),
        emg_frame(1, 20_000),
        b"$E,2,40000,1,2,3*0000\n",  # bad checksum
        b"\xff\xfe garbage\n",
        b"z" * 300 + b"\n",
        emg_frame(1, 30_000),  # a repeated seq
        emg_frame(5, 40_000),  # frames 2..4 were lost
        emg_frame(6, 40_000),  # time does not advance
        encode_frame("M", 1, 40_000, (1_000,)),
        emg_frame(7, 60_000),
    ]
    problems = [
        ("bad_checksum", 1), ("not_ascii", 1), ("line_too_long", 1), ("out_of_order_seq", 1),
        ("frames_lost", 1), ("time_went_backwards", 1),
    ]  # fmt: skip
    return lines, problems
