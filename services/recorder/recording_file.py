"""One MCAP file being written: where it goes, its schemas and channels registered on first
use, messages appended in small compressed chunks, and a proper finish (summary, indexes)."""

from __future__ import annotations

import datetime
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import BinaryIO

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

import orthosis
from orthosis.wire.messages import Message
from orthosis.wire.topic_schemas import json_schema_bytes, schema_name
from orthosis_services.bus import ServiceError
from orthosis_services.recorder.settings import Compression

PROFILE = ""  # no well-known profile fits: JSON messages with jsonschema schemas
LIBRARY = f"orthosis-recorder {orthosis.__version__}"
_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
_UINT32 = 1 << 32


class RecorderError(ServiceError):
    """The recording cannot be created or written."""


def recording_name(devices: Sequence[str], started: datetime.datetime) -> str:
    """``<device>[+<device>...]_<UTC time>.mcap``; '+' cannot occur in a device id."""
    who = "+".join(devices) if len(devices) <= 3 else f"{devices[0]}+{len(devices) - 1}-more"
    return f"{who}_{started.astimezone(datetime.UTC):%Y%m%dT%H%M%SZ}.mcap"


def create_output(
    *,
    output: Path | None,
    directory: Path | None,
    devices: Sequence[str],
    started: datetime.datetime,
) -> tuple[Path, BinaryIO]:
    """Create the file exclusively (a recording is never overwritten) and return it open.

    In ``directory`` a name already taken (two starts in one second) gets a ``-2``, ``-3``...
    """
    try:
        if output is not None:
            output.parent.mkdir(parents=True, exist_ok=True)
            return output, output.open("xb")
        if directory is None:
            raise RecorderError("no output file and no directory given")
        directory.mkdir(parents=True, exist_ok=True)
        base = recording_name(devices, started)
        for attempt in range(1, 1000):
            name = base if attempt == 1 else base.replace(".mcap", f"-{attempt}.mcap")
            try:
                return directory / name, (directory / name).open("xb")
            except FileExistsError:
                continue
        raise RecorderError(f"{directory}: no free file name like {base}")
    except FileExistsError:
        raise RecorderError(f"{output} exists: refusing to overwrite a recording") from None
    except OSError as error:
        raise RecorderError(f"cannot create the recording: {error}") from None


class RecordingFile:
    """Appends messages to an MCAP stream. Not thread-safe: one writer thread owns it."""

    def __init__(
        self,
        path: Path,
        stream: BinaryIO,
        *,
        chunk_size_bytes: int,
        compression: Compression,
        metadata: Mapping[str, str],
        library: str = LIBRARY,
    ) -> None:
        self.path = path
        self._stream = stream
        self._writer = Writer(
            stream,
            chunk_size=chunk_size_bytes,
            compression=_COMPRESSION[compression],
            # mcap 1.6 writes a summary offset to an empty attachment-index group, which
            # ``mcap doctor`` rejects; summary offsets are optional and readers do not need them.
            use_summary_offsets=False,
        )
        self._schemas: dict[type[Message], int] = {}
        self._channels: dict[str, int] = {}
        self.message_counts: dict[str, int] = {}
        self._unflushed = 0
        try:
            self._writer.start(profile=PROFILE, library=library)
            self._writer.add_metadata("recording", dict(metadata))
            self._stream.flush()  # the header is on disk before the first message arrives
        except OSError as error:
            stream.close()
            raise RecorderError(f"cannot write {path}: {error}") from None

    @property
    def messages_written(self) -> int:
        return sum(self.message_counts.values())

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the file so far (the open chunk not included)."""
        return self._stream.tell()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        self._writer.add_metadata(name, dict(data))

    def write(
        self,
        key: str,
        schema: type[Message],
        payload: bytes,
        *,
        log_time_ns: int,
        publish_time_ns: int,
        sequence: int | None,
    ) -> None:
        """Append one validated message's wire bytes to the channel of ``key``."""
        channel = self._channels.get(key)
        if channel is None:
            channel = self._register_channel(key, schema)
        self._writer.add_message(
            channel,
            log_time=log_time_ns,
            data=payload,
            publish_time=publish_time_ns,
            sequence=0 if sequence is None else sequence % _UINT32,  # MCAP's field is uint32
        )
        self.message_counts[key] = self.message_counts.get(key, 0) + 1
        self._unflushed += 1

    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS, so a crash loses nothing
        written so far (an empty chunk is not written)."""
        if self._unflushed:
            self._writer.flush()  # type: ignore[no-untyped-call]  # mcap lacks "-> None"
            self._unflushed = 0

    def finish(self, metadata: Mapping[str, str]) -> None:
        """Write the final metadata, the summary and the indexes, and close the file."""
        try:
            self._writer.add_metadata("recorder_stats", dict(metadata))
            self._writer.finish()  # type: ignore[no-untyped-call]  # mcap lacks "-> None"
            self._stream.flush()
        finally:
            self._stream.close()

    def abandon(self) -> None:
        """Close the file without finishing it (after a write error); it can be salvaged."""
        self._stream.close()

    def _register_channel(self, key: str, schema: type[Message]) -> int:
        schema_id = self._schemas.get(schema)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=schema_name(schema),
                encoding=SchemaEncoding.JSONSchema,
                data=json_schema_bytes(schema),
            )
            self._schemas[schema] = schema_id
        channel = self._writer.register_channel(
            topic=key,
            message_encoding=MessageEncoding.JSON,
            schema_id=schema_id,
            metadata={"device": key.split("/")[1], "zenoh_key": key},
        )
        self._channels[key] = channel
        return channel
