"""Reading an orthosis MCAP recording front to back: its channels checked against our topic
layout and schema versions, its messages with both timestamps, its metadata — and, for a
file that was never finished or is damaged, every message of its complete chunks.

The file is streamed (no index needed), so a recording whose summary is missing reads the
same way as a finished one; only what happens at the first damaged byte differs: an error
naming the repair command, or (``salvage=True``) the end of the salvage.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import zstandard
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Channel, DataEnd, Footer, Header, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader

from orthosis.errors import InvalidInputError
from orthosis.wire import keys
from orthosis.wire.messages import SCHEMA_VERSION, Message, decode
from orthosis.wire.topic_schemas import schema_name, schema_of_topic
from orthosis_services.recordings.errors import (
    REPAIR_HINT,
    DamagedRecordingError,
    ForeignRecordingError,
    NewerSchemaError,
    RecordingsError,
)

_SCHEMA_NAME = re.compile(r"^orthosis\.(?P<type>[A-Za-z]+)\.v(?P<version>\d+)$")
# What a damaged byte stream makes the mcap reader raise (short reads, bad lengths, CRCs,
# undecompressible chunks, invalid UTF-8 in strings).
_DAMAGE = (McapError, ValueError, struct.error, zstandard.ZstdError, IndexError, KeyError)


@dataclass(frozen=True)
class RecordedMessage:
    """One message as recorded: ``key`` the Zenoh key (= the MCAP topic), ``topic`` the part
    below ``orthosis/<device>/``, the wire bytes, ``log_time_ns`` (receive time) and
    ``publish_time_ns`` (sensor time where the message has one)."""

    key: str
    device: str
    topic: str
    schema: type[Message]
    payload: bytes
    log_time_ns: int
    publish_time_ns: int
    sequence: int

    def decoded(self) -> Message:
        return decode(self.schema, self.payload)


@dataclass
class McapContents:
    """Everything read from one file. ``complete``: the footer was reached; otherwise
    ``damage`` says what stopped the read at byte ``bytes_read`` of ``size_bytes``."""

    path: Path
    size_bytes: int
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[RecordedMessage] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    complete: bool = False
    damage: str | None = None
    bytes_read: int = 0

    def metadata_named(self, name: str) -> dict[str, str]:
        """The data of the last metadata record called ``name`` (empty if none)."""
        found = [record.metadata for record in self.metadata if record.name == name]
        return dict(found[-1]) if found else {}

    @property
    def devices(self) -> list[str]:
        return sorted({message.device for message in self.messages})


def read_mcap(path: Path, *, salvage: bool = False) -> McapContents:
    """Read ``path``. Raises ``ForeignRecordingError`` (not MCAP, or not ours),
    ``NewerSchemaError``, and — unless ``salvage`` — ``DamagedRecordingError`` naming the
    repair command; with ``salvage`` a damaged file yields what precedes the damage."""
    try:
        size = path.stat().st_size
        stream = path.open("rb")
    except OSError as error:
        raise RecordingsError(f"cannot open {path}: {error}") from None
    contents = McapContents(path=path, size_bytes=size)
    with stream:
        try:
            for record in _records(stream):
                contents.bytes_read = stream.tell()
                _take(contents, record)
        except InvalidMagic:
            raise ForeignRecordingError(
                f"{path} is not an MCAP file (it does not start with the MCAP magic bytes)"
            ) from None
        except RecordingsError:  # foreign or newer: ours, and a ValueError (below) too
            raise
        except EndOfFile:
            contents.damage = "the file ends before its footer: it was never finished"
        except _DAMAGE as error:
            contents.damage = f"corrupt data after byte {contents.bytes_read}: {error!r}"
    if contents.header is None:
        raise ForeignRecordingError(f"{path} is not an MCAP file (no header record)")
    library = contents.header.library or "an unknown writer"
    if not contents.channels and contents.damage is None and not library.startswith("orthosis"):
        # Ours may be empty (a rotated part of a quiet stretch); someone else's is foreign.
        raise ForeignRecordingError(f"{path} holds no channels at all (written by {library})")
    if contents.damage is not None and not salvage:
        raise DamagedRecordingError(
            f"{path} is damaged ({contents.damage}; read {contents.bytes_read} of "
            f"{size} bytes); " + REPAIR_HINT.format(path=path)
        )
    return contents


def _records(stream: BinaryIO) -> Iterator[object]:
    reader = StreamReader(stream, validate_crcs=True, record_size_limit=1 << 30)
    yield from reader.records


def _take(contents: McapContents, record: object) -> None:
    if isinstance(record, Header):
        contents.header = record
    elif isinstance(record, Schema):
        _check_schema(contents.path, record)
        contents.schemas[record.id] = record
    elif isinstance(record, Channel):
        contents.channels[record.id] = record
        _check_channel(contents, record)
    elif isinstance(record, McapMessage):
        contents.messages.append(_message(contents, record))
    elif isinstance(record, Metadata):
        contents.metadata.append(record)
    elif isinstance(record, DataEnd | Footer):
        contents.complete = contents.complete or isinstance(record, Footer)


def _check_schema(path: Path, schema: Schema) -> None:
    match = _SCHEMA_NAME.match(schema.name)
    if match is None:
        raise ForeignRecordingError(
            f"{path} is not an orthosis recording: schema {schema.name!r} is not one of ours "
            "(expected orthosis.<Type>.v<version>)"
        )
    version = int(match["version"])
    if version > SCHEMA_VERSION:
        raise NewerSchemaError(
            f"{path} was recorded with message schema version {version} "
            f"({schema.name}); this software reads schema version {SCHEMA_VERSION} and older: "
            "update orthosis to replay or read it"
        )


def _check_channel(contents: McapContents, channel: Channel) -> None:
    path = contents.path
    schema = contents.schemas.get(channel.schema_id)
    try:
        device = keys.device_of(channel.topic)
    except InvalidInputError:
        raise ForeignRecordingError(
            f"{path} is not an orthosis recording: topic {channel.topic!r} is not "
            "orthosis/<device>/..."
        ) from None
    topic = channel.topic.split("/", 2)[2]
    expected = schema_of_topic(topic)
    if expected is None or schema is None or schema.name != schema_name(expected):
        got = "no schema" if schema is None else f"schema {schema.name!r}"
        raise ForeignRecordingError(
            f"{path}: channel {channel.topic!r} of device {device!r} has {got}; this software "
            f"expects {'no such topic' if expected is None else schema_name(expected)!r}"
        )


def _message(contents: McapContents, record: McapMessage) -> RecordedMessage:
    channel = contents.channels.get(record.channel_id)
    if channel is None:
        raise McapError(f"message on unknown channel id {record.channel_id}")
    device, topic = channel.topic.split("/", 2)[1:]
    schema = schema_of_topic(topic)
    assert schema is not None  # checked when the channel was read
    return RecordedMessage(
        key=channel.topic,
        device=device,
        topic=topic,
        schema=schema,
        payload=record.data,
        log_time_ns=record.log_time,
        publish_time_ns=record.publish_time,
        sequence=record.sequence,
    )
