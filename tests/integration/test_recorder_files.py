"""The recorder's files in the worst and the long case, as a real process: SIGKILLed in the
middle of a session its file is refused with the repair hint, and ``orthosis recording
repair`` salvages everything but the last moments (the loss window) into a valid file;
with rotation a session becomes several finished files that together hold every message."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh

from orthosis.wire import keys
from orthosis.wire.messages import EmgSample, Event, encode
from orthosis_services.recordings.errors import DamagedRecordingError
from orthosis_services.recordings.mcap_reader import read_mcap
from tests.integration.conftest import Collector, StartService, put_message
from tests.mcap_doctor import assert_doctor_passes

DEVICE = "c1"
EMG_KEY = keys.sensor(DEVICE, keys.Modality.EMG)
TICK_NS = 10_000_000
LOSS_WINDOW_S = 2.0  # what the recorder promises: a crash loses at most about 2 s


def emg(seq: int) -> bytes:
    return encode(
        EmgSample(device=DEVICE, seq=seq, sensor_time_ns=seq * TICK_NS, kind="envelope",
                  emg=[float(seq % 9)] * 8)
    )  # fmt: skip


def publish_at_100_hz(session: zenoh.Session, first: int, count: int, *, batched: bool) -> None:
    """A sensor's pace (the data's own rate, not a synchronisation); ``batched``: as the
    services send streams (a recorder without a filter records those), else on the key."""
    start = time.monotonic()
    for seq in range(first, first + count):
        delay = start + (seq - first) * 0.01 - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        block = zenoh.CongestionControl.BLOCK
        if batched:
            put_message(session, EMG_KEY, emg(seq), congestion_control=block)
        else:
            session.put(EMG_KEY, emg(seq), congestion_control=block)


def wait_for_growth(path: Path, beyond_bytes: int, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not (path.exists() and path.stat().st_size > beyond_bytes):
        if time.monotonic() > deadline:
            raise AssertionError(f"{path} did not grow beyond {beyond_bytes} bytes")
        time.sleep(0.02)


def orthosis(*arguments: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "orthosis_services.cli.main", *arguments],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip


def test_a_killed_recorder_loses_at_most_the_loss_window_and_is_repaired(
    session: zenoh.Session, start_service: StartService, tmp_path: Path
) -> None:
    output = tmp_path / "crash.mcap"
    recorder = start_service(
        "recorder", "recorder", [DEVICE], "--device", DEVICE, "--output", str(output),
        "--flush-interval-s", "0.5",
    )  # fmt: skip
    size_at_start = output.stat().st_size  # the header is flushed before anything arrives
    publish_at_100_hz(session, 0, 300, batched=True)
    wait_for_growth(output, size_at_start)  # at least one chunk reached the disk
    recorder.kill()
    published_last_ns = 299 * TICK_NS

    with pytest.raises(DamagedRecordingError, match="orthosis recording repair"):
        read_mcap(output)
    info = orthosis("recording", "info", str(output))
    assert info.returncode == 1
    assert "orthosis recording repair" in info.stderr

    repaired = orthosis("recording", "repair", str(output))
    assert repaired.returncode == 0, repaired.stderr
    fixed = tmp_path / "crash.repaired.mcap"
    assert_doctor_passes(fixed)
    salvaged = [m for m in read_mcap(fixed).messages if m.key == EMG_KEY]
    assert salvaged, "nothing was salvaged"
    assert [m.payload for m in salvaged] == [emg(seq) for seq in range(len(salvaged))]
    lost_s = (published_last_ns - salvaged[-1].publish_time_ns) / 1e9
    assert lost_s <= LOSS_WINDOW_S, f"the crash lost {lost_s:.2f} s of the session"
    print(f"salvaged {len(salvaged)} of 300 samples; lost the last {lost_s:.2f} s")


def test_rotation_splits_a_session_into_finished_files_holding_every_message(
    session: zenoh.Session,
    start_service: StartService,
    collect: Callable[..., Collector[Any]],
    tmp_path: Path,
) -> None:
    output = tmp_path / "long.mcap"
    events = collect(keys.events(DEVICE), Event)
    recorder = start_service(
        "recorder", "recorder", [DEVICE], "--device", DEVICE, "--output", str(output),
        "--rotate-duration-s", "0.4", "--flush-interval-s", "0.1",
        "--key-expression", f"{keys.device_root(DEVICE)}/sensors/**",
    )  # fmt: skip
    publish_at_100_hz(session, 0, 150, batched=False)
    wait_for_growth(output.with_name("long.part003.mcap"), 0)  # rotated twice by now
    publish_at_100_hz(session, 150, 50, batched=False)
    session.put(keys.intent(DEVICE), b"{}")  # outside the filter: never recorded
    # A marker the recorder rejects: once it reports it, it has handled everything before.
    session.put(f"{keys.device_root(DEVICE)}/sensors/marker", b"{}")
    events.expect(
        lambda e: e.service == "recorder" and e.details.get("topic") == "sensors/marker",
        what="the recorder's rejection of the marker",
    )
    assert recorder.stop() == 0, recorder.log()

    parts = [output, *sorted(tmp_path.glob("long.part*.mcap"))]
    assert len(parts) >= 3
    recorded: list[bytes] = []
    last = output
    for number, part in enumerate(parts, start=1):
        assert_doctor_passes(part)
        contents = read_mcap(part)
        assert contents.complete
        meta = contents.metadata_named("recording")
        assert meta["part"] == str(number)
        if number > 1:
            assert meta["previous_part"] == parts[number - 2].name
        assert {m.key for m in contents.messages} <= {EMG_KEY}
        recorded.extend(m.payload for m in contents.messages)
        last = part
    assert recorded == [emg(seq) for seq in range(200)], "rotation lost or repeated messages"
    assert read_mcap(last).metadata_named("recorder_stats")["files"] == str(len(parts))
