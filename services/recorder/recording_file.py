"""One MCAP file being written: where it goes, its schemas and channels registered on first
use, messages appended in small compressed chunks, and a proper finish (summary, indexes) —
or, when the disk refuses a write, an end on the last whole record with what it holds."""

from __future__ import annotations

import contextlib
import datetime
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any, cast

from mcap.data_stream import RecordBuilder
from mcap.records import DataEnd, Footer, Metadata
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

import orthosis
from orthosis.wire.messages import Message
from orthosis.wire.topic_schemas import json_schema_bytes, schema_name
from orthosis_services.bus import ServiceError
from orthosis_services.recorder.chunk_index_spill import SpilledChunkIndexes, spill_chunk_indexes
from orthosis_services.recorder.file_sink import FileSink
from orthosis_services.recorder.settings import Compression

PROFILE = ""  # no well-known profile fits: JSON messages with jsonschema schemas
LIBRARY = f"orthosis-recorder {orthosis.__version__}"
_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
_UINT32 = 1 << 32
_MCAP_MAGIC = b"\x89MCAP0\r\n"
# The MCAP writer never closes a chunk on its own: ``RecordingFile`` does, at a size it
# counts, so that it knows which messages a failed write took with it.
_NEVER = 1 << 62
# Bytes of a message record besides its data: opcode, length, channel, sequence, two times.
_MESSAGE_RECORD_BYTES = 1 + 8 + 2 + 4 + 8 + 8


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
) -> tuple[Path, FileSink]:
    """Create the file exclusively (a recording is never overwritten) and return it open.

    In ``directory`` a name already taken (two starts in one second) gets a ``-2``, ``-3``...
    """
    try:
        if output is not None:
            output.parent.mkdir(parents=True, exist_ok=True)
            return output, FileSink.create(output)
        if directory is None:
            raise RecorderError("no output file and no directory given")
        directory.mkdir(parents=True, exist_ok=True)
        base = recording_name(devices, started)
        for attempt in range(1, 1000):
            name = base if attempt == 1 else base.replace(".mcap", f"-{attempt}.mcap")
            try:
                return directory / name, FileSink.create(directory / name)
            except FileExistsError:
                continue
        raise RecorderError(f"{directory}: no free file name like {base}")
    except FileExistsError:
        raise RecorderError(f"{output} exists: refusing to overwrite a recording") from None
    except OSError as error:
        raise RecorderError(f"cannot create the recording: {error}") from None


class RecordingFile:
    """Appends messages to an MCAP stream. Not thread-safe: one writer thread owns it.

    ``message_counts`` are the messages on disk (in a chunk the file holds whole); the ones
    added since the last chunk are ``unwritten`` until the next ``flush``.
    """

    def __init__(
        self,
        path: Path,
        sink: FileSink,
        *,
        chunk_size_bytes: int,
        compression: Compression,
        metadata: Mapping[str, str],
        library: str = LIBRARY,
    ) -> None:
        self.path = path
        self._sink = sink
        self._chunk_size_bytes = chunk_size_bytes
        self._writer = Writer(
            cast(IO[Any], sink),
            chunk_size=_NEVER,
            compression=_COMPRESSION[compression],
            # mcap 1.6 writes a summary offset to an empty attachment-index group, which
            # ``mcap doctor`` rejects; summary offsets are optional and readers do not need them.
            use_summary_offsets=False,
        )
        self._schemas: dict[type[Message], int] = {}
        self._channels: dict[str, int] = {}
        self.message_counts: dict[str, int] = {}
        self.unwritten: dict[str, int] = {}
        self._chunk_bytes = 0
        self._chunk_indexes: SpilledChunkIndexes | None = None
        try:
            # An hour of chunk indexes held in memory was the recorder's growth.
            self._chunk_indexes = spill_chunk_indexes(self._writer, path.parent)
            # The header is on disk before the first message arrives (the sink is unbuffered).
            self._writer.start(profile=PROFILE, library=library)
            self._writer.add_metadata("recording", dict(metadata))
        except OSError as error:
            self._close_chunk_indexes()
            sink.close()
            raise RecorderError(f"cannot write {path}: {error}") from None

    @property
    def messages_written(self) -> int:
        return sum(self.message_counts.values())

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the file so far (the open chunk not included)."""
        return self._sink.tell()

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
        """Append one validated message's wire bytes to the channel of ``key``; the chunk
        is closed once it holds ``chunk_size_bytes`` (``OSError`` if the disk refuses it)."""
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
        self.unwritten[key] = self.unwritten.get(key, 0) + 1
        self._chunk_bytes += len(payload) + _MESSAGE_RECORD_BYTES
        if self._chunk_bytes >= self._chunk_size_bytes:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS, so a crash loses nothing
        written so far (an empty chunk is not written). ``OSError`` if the disk refuses it:
        its messages stay ``unwritten`` unless the chunk itself got through."""
        if not self.unwritten:
            return
        chunks = self._sink.chunks_written
        try:
            self._writer.flush()  # type: ignore[no-untyped-call]  # mcap lacks "-> None"
        finally:
            if self._sink.chunks_written > chunks:  # on disk, even if its index was refused
                for key, count in self.unwritten.items():
                    self.message_counts[key] = self.message_counts.get(key, 0) + count
                self.unwritten = {}
                self._chunk_bytes = 0

    def finish(self, metadata: Mapping[str, str]) -> None:
        """Write the final metadata, the summary and the indexes, and close the file;
        ``OSError`` (the file still open) if the disk refuses it: see ``end_unfinished``."""
        self.flush()
        self._writer.add_metadata("recorder_stats", dict(metadata))
        self._writer.finish()  # type: ignore[no-untyped-call]  # mcap lacks "-> None"
        self._sink.close()
        self._close_chunk_indexes()

    def end_unfinished(self, metadata: Mapping[str, str]) -> bool:
        """After a refused write: cut the file back to its last whole record and end it
        there with ``metadata`` (as ``recording_end``), a data end and a footer without
        summary — a few hundred bytes, which the cut usually freed. True if that end was
        written; otherwise the file stops on a record boundary (``orthosis recording
        repair`` reads all of it). Closes the file; never raises."""
        ended = False
        try:
            for tail in (_tail(metadata), _tail(None)):
                self._sink.cut_back()
                try:
                    self._sink.write(tail)
                except OSError:
                    continue
                ended = True
                break
            self._sink.cut_back()
        except OSError:
            pass  # cannot even truncate (the disk is gone): the reader stops at the damage
        finally:
            self.abandon()
        return ended

    def abandon(self) -> None:
        """Close the file without finishing it (after a write error); it can be salvaged."""
        with contextlib.suppress(OSError):  # nothing is buffered: what reached the file is there
            self._sink.close()
        self._close_chunk_indexes()

    def _close_chunk_indexes(self) -> None:
        if self._chunk_indexes is not None:
            with contextlib.suppress(OSError):  # an unlinked file: closing it frees its space
                self._chunk_indexes.close()

    def _register_channel(self, key: str, schema: type[Message]) -> int:
        schema_id = self._schemas.get(schema)
        if schema_id is None:
            data = json_schema_bytes(schema)
            schema_id = self._writer.register_schema(
                name=schema_name(schema), encoding=SchemaEncoding.JSONSchema, data=data
            )
            self._schemas[schema] = schema_id
            self._chunk_bytes += len(data) + 256
        channel = self._writer.register_channel(
            topic=key,
            message_encoding=MessageEncoding.JSON,
            schema_id=schema_id,
            metadata={"device": key.split("/")[1], "zenoh_key": key},
        )
        self._channels[key] = channel
        self._chunk_bytes += len(key) + 256
        return channel


def _tail(metadata: Mapping[str, str] | None) -> bytes:
    """The records that end a file whose writer failed: its summary is left out."""
    builder = RecordBuilder()
    if metadata is not None:
        Metadata(name="recording_end", metadata=dict(metadata)).write(builder)
    DataEnd(data_section_crc=0).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    records: bytes = builder.end()  # type: ignore[no-untyped-call]  # mcap lacks "-> bytes"
    return records + _MCAP_MAGIC
