"""Salvage of a recording that was never finished (the recorder was killed, the disk filled
up) or is damaged: every message of its complete chunks, with its schemas, channels and
metadata, copied into a new, finished MCAP file. The original is never modified."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer

import orthosis
from orthosis_services.recordings.errors import RecordingsError
from orthosis_services.recordings.mcap_reader import read_mcap

REPAIRER = f"orthosis-repair {orthosis.__version__}"


@dataclass(frozen=True)
class RepairResult:
    source: Path
    output: Path
    messages: int
    was_complete: bool
    damage: str | None
    bytes_read: int
    size_bytes: int
    last_log_time_ns: int | None


def repaired_name(path: Path) -> Path:
    return path.with_name(f"{path.stem}.repaired.mcap")


def repair(path: Path, output: Path | None = None) -> RepairResult:
    """Copy everything salvageable of ``path`` into ``output`` (default
    ``<stem>.repaired.mcap`` beside it; never overwritten). A file that was already
    complete is copied too, so the command is safe to run on any recording."""
    contents = read_mcap(path, salvage=True)
    target = output if output is not None else repaired_name(path)
    try:
        stream = target.open("xb")
    except FileExistsError:
        raise RecordingsError(f"{target} exists: refusing to overwrite it") from None
    except OSError as error:
        raise RecordingsError(f"cannot create {target}: {error}") from None
    header = contents.header
    assert header is not None  # read_mcap refuses a file without one
    with stream:
        # No summary offsets: see recorder.recording_file (mcap doctor and empty groups).
        writer = Writer(stream, compression=CompressionType.ZSTD, use_summary_offsets=False)
        writer.start(profile=header.profile, library=header.library or REPAIRER)
        schema_ids = {
            old: writer.register_schema(name=s.name, encoding=s.encoding, data=s.data)
            for old, s in contents.schemas.items()
        }
        channel_ids = {
            old: writer.register_channel(
                topic=c.topic,
                message_encoding=c.message_encoding,
                schema_id=schema_ids.get(c.schema_id, 0),
                metadata=dict(c.metadata),
            )
            for old, c in contents.channels.items()
        }
        by_topic = {channel.topic: old for old, channel in contents.channels.items()}
        for record in contents.metadata:
            writer.add_metadata(record.name, dict(record.metadata))
        for message in contents.messages:
            writer.add_message(
                channel_ids[by_topic[message.key]],
                log_time=message.log_time_ns,
                data=message.payload,
                publish_time=message.publish_time_ns,
                sequence=message.sequence,
            )
        writer.add_metadata(
            "repair",
            {
                "source": str(path),
                "software": REPAIRER,
                "source_complete": str(contents.complete).lower(),
                "damage": contents.damage or "",
                "bytes_salvaged": str(contents.bytes_read),
                "source_bytes": str(contents.size_bytes),
                "messages_salvaged": str(len(contents.messages)),
            },
        )
        writer.finish()  # type: ignore[no-untyped-call]  # mcap lacks "-> None"
    return RepairResult(
        source=path,
        output=target,
        messages=len(contents.messages),
        was_complete=contents.complete,
        damage=contents.damage,
        bytes_read=contents.bytes_read,
        size_bytes=contents.size_bytes,
        last_log_time_ns=max((m.log_time_ns for m in contents.messages), default=None),
    )
