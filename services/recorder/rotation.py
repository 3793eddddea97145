"""A recording as a series of MCAP files: a new part begins when the current one has grown
past a size or lasted a duration; every part is a finished, self-contained file (its own
schemas, channels and metadata) naming its part number and its predecessor.

Rotation is checked when the writer flushes (at least every ``flush_interval_s``), so a part
may exceed the size limit by at most one flush interval of traffic.
"""

from __future__ import annotations

import datetime
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from orthosis.wire.messages import DeviceConfig, Message, ModelAnnouncement
from orthosis_services.recorder.recording_file import RecordingFile, create_output
from orthosis_services.recorder.settings import RecorderSettings


def part_path(first: Path, part: int) -> Path:
    """``session.mcap`` → ``session.part002.mcap`` for part 2 (part 1 is the file itself)."""
    return first if part == 1 else first.with_name(f"{first.stem}.part{part:03d}.mcap")


class RotatingRecording:
    """The recorder's file: ``write``/``flush`` as ``RecordingFile``, plus rotation and the
    model and config versions seen (metadata ``versions`` of each part). One writer thread."""

    def __init__(
        self,
        settings: RecorderSettings,
        metadata: Mapping[str, str],
        *,
        devices: Sequence[str],
        wall_clock_ns: Callable[[], int],
    ) -> None:
        self._settings = settings
        self._metadata = dict(metadata)
        self._devices = list(devices)
        self._clock_ns = wall_clock_ns
        self.paths: list[Path] = []
        self.message_counts: dict[str, int] = {}
        self._model_versions: dict[str, set[int]] = {}
        self._config_versions: dict[str, set[int]] = {}
        self._file = self._open(1)

    @property
    def path(self) -> Path:
        return self._file.path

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
        self._file.write(
            key, schema, payload,
            log_time_ns=log_time_ns, publish_time_ns=publish_time_ns, sequence=sequence,
        )  # fmt: skip
        self.message_counts[key] = self.message_counts.get(key, 0) + 1
        if isinstance(message, ModelAnnouncement):
            self._model_versions.setdefault(message.device, set()).add(message.model_version)
        elif isinstance(message, DeviceConfig):
            self._config_versions.setdefault(message.device, set()).add(message.config_version)

    def flush(self) -> None:
        self._file.flush()
        if self._due():
            self._rotate()

    def finish(self, stats: Mapping[str, str]) -> None:
        self._file.add_metadata("versions", self._versions())
        self._file.finish(stats)

    def abandon(self) -> None:
        self._file.abandon()

    def _due(self) -> bool:
        settings = self._settings
        size = settings.rotate_size_bytes
        if size is not None and self._file.bytes_written >= size:
            return True
        if settings.rotate_duration_s is not None:
            age_s = (self._clock_ns() - self._opened_ns) / 1e9
            return age_s >= settings.rotate_duration_s
        return False

    def _rotate(self) -> None:
        previous = self._file
        part = len(self.paths) + 1
        self._file = self._open(part, previous=previous.path)
        previous.add_metadata("versions", self._versions())
        previous.finish(
            {"messages_written": str(previous.messages_written), "next_part": self._file.path.name}
        )

    def _open(self, part: int, previous: Path | None = None) -> RecordingFile:
        self._opened_ns = self._clock_ns()
        started = datetime.datetime.fromtimestamp(self._opened_ns / 1e9, datetime.UTC)
        output = self._settings.output
        path, stream = create_output(
            output=None if output is None else part_path(output, part),
            directory=self._settings.directory,
            devices=self._devices,
            started=started,
        )
        metadata = {**self._metadata, "part": str(part)}
        if previous is not None:
            metadata["previous_part"] = previous.name
        self.paths.append(path)
        return RecordingFile(
            path,
            stream,
            chunk_size_bytes=self._settings.chunk_size_bytes,
            compression=self._settings.compression,
            metadata=metadata,
        )

    def _versions(self) -> dict[str, str]:
        """Model and config versions seen per device so far, e.g. ``model_versions.d1``."""
        versions: dict[str, str] = {}
        for name, table in (("model", self._model_versions), ("config", self._config_versions)):
            for device, seen in sorted(table.items()):
                versions[f"{name}_versions.{device}"] = ",".join(str(v) for v in sorted(seen))
        return versions
