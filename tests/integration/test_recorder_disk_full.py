"""The recorder's disk filling up, as a real process writing into a small tmpfs the test
mounts (root only): the recorder stays up, says so on the bus and in its log, keeps the file
it was writing readable (ended on its last whole record), drops and counts every message it
cannot write, and records into a new file once space returns — received = written + counted.

The recorder is off the control path (its subscribers never wait), so no motor is run here.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from orthosis.wire import keys
from orthosis.wire.messages import EmgSample, Event, decode, encode
from orthosis_services.recordings.mcap_reader import McapContents, read_mcap
from tests.integration.conftest import Collect, StartService
from tests.integration.tmpfs import mounted_tmpfs
from tests.mcap_doctor import assert_doctor_passes

DEVICE = "f1"
EMG_KEY = keys.sensor(DEVICE, keys.Modality.EMG)
DISK_BYTES = 2 * 1024 * 1024
FILLER_BYTES = 1536 * 1024  # leaves the recorder about half a MiB: full within seconds
RATE_HZ = 1000
AFTER_RECOVERY = 500  # messages published once the recorder writes again
WAIT_S = 60.0


def emg(seq: int) -> bytes:
    return encode(
        EmgSample(device=DEVICE, seq=seq, sensor_time_ns=seq * 1_000_000, kind="envelope",
                  emg=[float(seq % 9)] * 8)
    )  # fmt: skip


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 2 MiB tmpfs, unmounted at the end (request it before ``start_service``, so that
    the recorder is stopped first)."""
    with mounted_tmpfs(tmp_path / "small-disk", str(DISK_BYTES), why="a small disk") as disk:
        yield disk


class PacedPublisher(threading.Thread):
    """EMG samples at ``RATE_HZ`` (the data's own pace), seq 0, 1, ...; ``stop_at`` ends it."""

    def __init__(self, session: zenoh.Session) -> None:
        super().__init__(name="paced EMG", daemon=True)
        self._session = session
        self.published = 0
        self._limit: int | None = None
        self._stopped = threading.Event()

    def stop_at(self, count: int) -> None:
        self._limit = count

    def run(self) -> None:
        start = time.monotonic()
        while not self._stopped.is_set() and (self._limit is None or self.published < self._limit):
            delay = start + self.published / RATE_HZ - time.monotonic()
            if delay > 0:
                self._stopped.wait(delay)  # pacing a sensor stream, not synchronisation
            block = zenoh.CongestionControl.BLOCK
            self._session.put(EMG_KEY, emg(self.published), congestion_control=block)
            self.published += 1

    def close(self) -> None:
        self._stopped.set()
        self.join(10.0)


def test_a_full_disk_costs_counted_messages_never_the_recorder_or_its_files(
    small_disk: Path, session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    filler = small_disk / "filler"
    filler.write_bytes(b"\xff" * FILLER_BYTES)
    recordings = small_disk / "recordings"
    events = collect(keys.events(DEVICE), Event)
    recorder = start_service(
        "recorder", "recorder", [DEVICE], "--device", DEVICE, "--directory", str(recordings),
        "--key-expression", f"{keys.device_root(DEVICE)}/sensors/**", "--compression", "none",
        "--chunk-size-bytes", "16384", "--flush-interval-s", "0.2", "--event-interval-s", "0.5",
    )  # fmt: skip
    publisher = PacedPublisher(session)
    publisher.start()
    try:
        suspended = events.expect(
            lambda e: e.service == "recorder" and e.kind == "recording_suspended",
            what="the recorder saying the disk is full", timeout_s=WAIT_S,
        )  # fmt: skip
        published_when_full = publisher.published
        # Messages keep coming while the disk is full: the recorder counts what it drops and
        # reports the count again and again (rate-limited), until the window holds 300.
        enough = suspended.details["lost_unwritten"] + 300
        report = events.expect(
            lambda e: e.details.get("reason") == "recorder_disk_full"
            and e.details["count"] >= enough,
            what=f"a report of {enough} messages dropped on the full disk", timeout_s=WAIT_S,
        )  # fmt: skip
        assert recorder.process.poll() is None, recorder.log()
        filler.unlink()  # space returns
        freed = time.monotonic()
        resumed = events.expect(
            lambda e: e.service == "recorder" and e.kind == "recording_resumed",
            what="the recorder writing again", timeout_s=WAIT_S,
        )  # fmt: skip
        recovery_s = time.monotonic() - freed
        publisher.stop_at(publisher.published + AFTER_RECOVERY)
        publisher.join(WAIT_S)
        assert not publisher.is_alive(), "the publisher did not finish"
    finally:
        publisher.close()
    published = publisher.published
    # A marker the recorder rejects: once it reports it, it has handled everything before.
    session.put(f"{keys.device_root(DEVICE)}/sensors/marker", b"{}")
    events.expect(
        lambda e: e.service == "recorder" and e.details.get("topic") == "sensors/marker",
        what="the recorder's rejection of the marker",
    )
    assert recorder.process.poll() is None, "the recorder died:\n" + recorder.log()
    assert recorder.stop() == 0, recorder.log()
    log = recorder.log()
    assert "recording_suspended" in log, log
    assert "No space left on device" in log, log

    # The file being written when the disk filled up is ended on its last whole record: valid
    # MCAP without a summary, with why it ended; the new one is a finished file.
    full_path = Path(suspended.details["path"])
    assert suspended.severity == "error"
    assert suspended.details["file_ended"] is True, suspended
    full = read_mcap(full_path)
    assert full.complete
    assert full.damage is None
    assert full.metadata_named("recording_end")["ended"] == "write refused"
    assert_doctor_passes(full_path)
    after_path = Path(resumed.details["path"])
    after = read_mcap(after_path)
    assert after.complete
    assert after.metadata_named("recording")["previous_part"] == full_path.name
    assert_doctor_passes(after_path)
    assert sorted(recordings.glob("*.mcap")) == sorted([full_path, after_path])

    # No silent loss: received = written + dropped, and the drops are exactly one gap.
    written = seqs(full) + seqs(after)
    stats = after.metadata_named("recorder_stats")
    dropped_disk_full = int(stats["dropped_disk_full"])
    dropped_queue_full = int(stats["dropped_queue_full"])
    assert written == sorted(set(written)), "messages repeated or out of order"
    assert len(written) == int(stats["messages_written"])
    assert published == len(written) + dropped_disk_full + dropped_queue_full
    assert dropped_queue_full == 0, stats
    first_lost = len(seqs(full))
    lost = list(range(first_lost, first_lost + dropped_disk_full))
    assert written == [s for s in range(published) if s not in set(lost)]
    assert resumed.details["dropped"] == dropped_disk_full
    assert int(report.details["count"]) <= dropped_disk_full
    assert seqs(after)[-1] == published - 1  # everything after the recovery is recorded
    print(
        f"disk full after {published_when_full} of {published} messages; lost seq "
        f"{lost[0]}..{lost[-1]} ({dropped_disk_full}, all counted: "
        f"{suspended.details['lost_unwritten']} of the refused chunk, the rest while full); "
        f"recording again {recovery_s:.2f} s after the space returned "
        f"({resumed.details['seconds_without_file']} s without a file)"
    )


def seqs(contents: McapContents) -> list[int]:
    return [
        decode(EmgSample, m.payload).seq for m in contents.messages if m.key == EMG_KEY
    ]  # fmt: skip
