"""A recording as a series of MCAP files: a new part begins when the current one has grown
past a size or lasted a duration; every part is a finished, self-contained file (its own
schemas, channels and metadata) naming its part number and its predecessor.

Rotation is checked when the writer flushes (at least every ``flush_interval_s``), so a part
may exceed the size limit by at most one flush interval of traffic.

A write the disk refuses (ENOSPC, a read-only or vanished filesystem) never stops the
recorder: the file is ended on its last whole record, messages are dropped and counted per
key (``take_drops``) while there is no file, and a new part is started once the directory has
room again (``disk_full``). Both turns are told as notices (``take_notices``).
"""

from __future__ import annotations

import contextlib
import datetime
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from orthosis.wire.messages import DeviceConfig, Message, ModelAnnouncement
from orthosis_services.bus.notice import Notice
from orthosis_services.recorder.disk_full import Suspension
from orthosis_services.recorder.recording_file import RecorderError, RecordingFile, create_output
from orthosis_services.recorder.settings import RecorderSettings

logger = logging.getLogger(__name__)

# Free space that makes a new file worth trying, in chunks (and at least this many bytes).
_RESUME_CHUNKS = 4
_RESUME_MIN_BYTES = 256 * 1024


def part_path(first: Path, part: int) -> Path:
    """``session.mcap`` → ``session.part002.mcap`` for part 2 (part 1 is the file itself)."""
    return first if part == 1 else first.with_name(f"{first.stem}.part{part:03d}.mcap")


class RotatingRecording:
    """The recorder's file: ``write``/``flush`` as ``RecordingFile``, plus rotation, the
    model and config versions seen (metadata ``versions`` of each part), and the stretches
    without a file while the disk refuses writes. One writer thread."""

    def __init__(
        self,
        settings: RecorderSettings,
        metadata: Mapping[str, str],
        *,
        devices: Sequence[str],
        wall_clock_ns: Callable[[], int],
        monotonic_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self._settings = settings
        self._metadata = dict(metadata)
        self._devices = list(devices)
        self._clock_ns = wall_clock_ns
        self._monotonic_ns = monotonic_ns
        self.paths: list[Path] = []
        self._closed_counts: dict[str, int] = {}
        self._model_versions: dict[str, set[int]] = {}
        self._config_versions: dict[str, set[int]] = {}
        #: Messages lost because the disk refused them, since the start.
        self.dropped_disk_full = 0
        self._unreported: dict[str, int] = {}
        self._notices: list[Notice] = []
        self._suspension: Suspension | None = None
        self._file: RecordingFile | None = self._open(1)

    @property
    def path(self) -> Path:
        """The file being written, or the last one while there is none."""
        return self.paths[-1]

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages on disk per key, over every part."""
        counts = dict(self._closed_counts)
        if self._file is not None:
            for key, count in self._file.message_counts.items():
                counts[key] = counts.get(key, 0) + count
        return counts

    @property
    def messages_written(self) -> int:
        return sum(self.message_counts.values())

    def write(
        self,
        key: str,
        schema: type[Message],
        message: Message,
        payload: bytes,
        *,
        log_time_ns: int,
        publish_time_ns: int,
        sequence: int | None,
    ) -> None:
        if self._file is None:
            self._drop({key: 1})
            return
        try:
            self._file.write(
                key, schema, payload,
                log_time_ns=log_time_ns, publish_time_ns=publish_time_ns, sequence=sequence,
            )  # fmt: skip
        except OSError as error:
            self._suspend(str(error))
            return
        if isinstance(message, ModelAnnouncement):
            self._model_versions.setdefault(message.device, set()).add(message.model_version)
        elif isinstance(message, DeviceConfig):
            self._config_versions.setdefault(message.device, set()).add(message.config_version)

    def flush(self) -> None:
        """Close the open chunk; rotate when due; without a file, try a new one if there
        is room again."""
        if self._file is None:
            self._try_resume()
            return
        try:
            self._file.flush()
        except OSError as error:
            self._suspend(str(error))
            return
        if self._due():
            self._rotate()

    def finish(self, stats: Mapping[str, str]) -> None:
        """Finish the current file (none while the disk refuses writes: said in the log)."""
        file = self._file
        if file is None:
            logger.error("no file to finish: the disk has refused writes since %s", self.path)
            return
        self._file = None
        try:
            file.add_metadata("versions", self._versions())
            file.finish(stats)
        except OSError as error:
            self._drop(file.unwritten)
            ended = file.end_unfinished({**stats, "ended": f"finish refused: {error}"})
            logger.error("%s: finishing refused (%s); ended without summary: %s",
                         file.path, error, ended)  # fmt: skip
        self._add_closed(file)

    def abandon(self) -> None:
        if self._file is not None:
            self._file.abandon()

    def take_drops(self) -> dict[str, int]:
        """Messages the disk refused per key since the last call, to be reported."""
        drops, self._unreported = self._unreported, {}
        return drops

    def take_notices(self) -> list[Notice]:
        notices, self._notices = self._notices, []
        return notices

    def _suspend(self, reason: str) -> None:
        file = self._file
        assert file is not None
        self._file = None
        lost = dict(file.unwritten)
        ended = file.end_unfinished(
            {"ended": "write refused", "error": reason,
             "messages_written": str(file.messages_written)}
        )  # fmt: skip
        self._add_closed(file)
        directory = self._settings.directory or file.path.parent
        resume_bytes = max(_RESUME_CHUNKS * self._settings.chunk_size_bytes, _RESUME_MIN_BYTES)
        self._suspension = Suspension(self._monotonic_ns(), reason, directory, resume_bytes)
        self._drop(lost)
        how = "ended there" if ended else "cut back to its last whole record"
        self._notices.append(
            Notice(
                "recording_suspended", "error",
                f"cannot write {file.path} ({reason}): it keeps {file.messages_written} "
                f"message(s), {how}; {sum(lost.values())} not yet written are lost, and every "
                "message is dropped and counted until there is room for a new file",
                {"path": str(file.path), "error": reason, "file_ended": ended,
                 "messages_in_file": file.messages_written, "lost_unwritten": sum(lost.values())},
            )
        )  # fmt: skip

    def _try_resume(self) -> None:
        suspension = self._suspension
        assert suspension is not None
        now_ns = self._monotonic_ns()
        if not suspension.worth_trying(now_ns):
            return
        try:
            self._file = self._open(len(self.paths) + 1, previous=self.path)
        except RecorderError as error:
            suspension.failed_again(now_ns, str(error))
            return
        self._suspension = None
        without_s = (now_ns - suspension.since_ns) / 1e9
        self._notices.append(
            Notice(
                "recording_resumed", "info",
                f"recording again to {self.path} after {without_s:.1f} s without a file; "
                f"{suspension.dropped_total} message(s) dropped meanwhile, all counted",
                {"path": str(self.path), "seconds_without_file": round(without_s, 3),
                 "dropped": suspension.dropped_total},
            )
        )  # fmt: skip

    def _drop(self, counts: Mapping[str, int]) -> None:
        for key, count in counts.items():
            self._unreported[key] = self._unreported.get(key, 0) + count
            self.dropped_disk_full += count
        if self._suspension is not None:
            self._suspension.drop(dict(counts))

    def _add_closed(self, file: RecordingFile) -> None:
        for key, count in file.message_counts.items():
            self._closed_counts[key] = self._closed_counts.get(key, 0) + count

    def _due(self) -> bool:
        settings = self._settings
        size = settings.rotate_size_bytes
        assert self._file is not None
        if size is not None and self._file.bytes_written >= size:
            return True
        if settings.rotate_duration_s is not None:
            age_s = (self._clock_ns() - self._opened_ns) / 1e9
            return age_s >= settings.rotate_duration_s
        return False

    def _rotate(self) -> None:
        previous = self._file
        assert previous is not None
        try:
            self._file = self._open(len(self.paths) + 1, previous=previous.path)
        except RecorderError as error:  # no room for the next part: none for this one either
            self._suspend(str(error))
            return
        stats = {"messages_written": str(previous.messages_written), "next_part": self.path.name}
        try:
            previous.add_metadata("versions", self._versions())
            previous.finish(stats)
        except OSError as error:  # every message of it is on disk: only its summary is lost
            previous.end_unfinished({**stats, "ended": f"finish refused: {error}"})
        self._add_closed(previous)

    def _open(self, part: int, previous: Path | None = None) -> RecordingFile:
        opened_ns = self._clock_ns()
        started = datetime.datetime.fromtimestamp(opened_ns / 1e9, datetime.UTC)
        output = self._settings.output
        path, sink = create_output(
            output=None if output is None else part_path(output, part),
            directory=self._settings.directory,
            devices=self._devices,
            started=started,
        )
        metadata = {**self._metadata, "part": str(part)}
        if previous is not None:
            metadata["previous_part"] = previous.name
        try:
            file = RecordingFile(
                path,
                sink,
                chunk_size_bytes=self._settings.chunk_size_bytes,
                compression=self._settings.compression,
                metadata=metadata,
            )
        except RecorderError:
            with contextlib.suppress(OSError):
                path.unlink()  # a header without room for anything else: not a recording
            raise
        self.paths.append(path)
        self._opened_ns = opened_ns
        return file

    def _versions(self) -> dict[str, str]:
        """Model and config versions seen per device so far, e.g. ``model_versions.d1``."""
        versions: dict[str, str] = {}
        for name, table in (("model", self._model_versions), ("config", self._config_versions)):
            for device, seen in sorted(table.items()):
                versions[f"{name}_versions.{device}"] = ",".join(str(v) for v in sorted(seen))
        return versions
