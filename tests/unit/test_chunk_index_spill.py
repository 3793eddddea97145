"""The recorder's chunk indexes kept on disk: the MCAP file is byte for byte what mcap's own
writer writes, its summary indexes every chunk, the writer's memory does not hold them, and
an mcap whose writer changed is refused loudly."""

from __future__ import annotations

import io
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from orthosis_services.recorder.chunk_index_spill import spill_chunk_indexes

CHANNELS = 5
CHUNKS = 40


def write_file(spill_into: Path | None) -> tuple[bytes, int | None]:
    """CHUNKS chunks of one message per channel, through mcap's writer, indexes spilled or
    not; the bytes and how many indexes were spilled."""
    stream = io.BytesIO()
    writer = Writer(stream, chunk_size=1 << 62, compression=CompressionType.ZSTD)
    spill = spill_chunk_indexes(writer, spill_into) if spill_into is not None else None
    writer.start(profile="", library="test")
    schema = writer.register_schema(name="s", encoding="jsonschema", data=b"{}")
    channels = [
        writer.register_channel(
            topic=f"orthosis/d1/t{i}", message_encoding="json", schema_id=schema
        )
        for i in range(CHANNELS)
    ]
    for chunk in range(CHUNKS):
        for index, channel in enumerate(channels):
            time_ns = chunk * 1_000_000 + index
            data = b'{"chunk": %d, "channel": %d}' % (chunk, index)
            writer.add_message(channel, log_time=time_ns, data=data, publish_time=time_ns)
        writer.flush()  # type: ignore[no-untyped-call]
    writer.finish()  # type: ignore[no-untyped-call]
    if spill is None:
        return stream.getvalue(), None
    spill.close()
    return stream.getvalue(), len(spill)


def test_the_file_is_byte_for_byte_what_mcap_writes_on_its_own(tmp_path: Path) -> None:
    spilled, spilled_indexes = write_file(tmp_path)
    plain, _ = write_file(None)
    assert spilled_indexes == CHUNKS
    assert spilled == plain


def test_the_summary_indexes_every_chunk_and_the_messages_read_back(tmp_path: Path) -> None:
    data, _ = write_file(tmp_path)
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    assert summary is not None
    assert len(summary.chunk_indexes) == CHUNKS
    assert sorted(index.message_start_time for index in summary.chunk_indexes) == [
        chunk * 1_000_000 for chunk in range(CHUNKS)
    ]
    messages = list(reader.iter_messages(starting_at=10_000_000, ending_before=12_000_000))
    assert [message.log_time for _s, _c, message in messages] == [
        chunk * 1_000_000 + index for chunk in (10, 11) for index in range(CHANNELS)
    ]


def test_the_indexes_leave_the_writers_memory_and_no_file_is_left_behind(tmp_path: Path) -> None:
    stream = io.BytesIO()
    writer = Writer(stream, chunk_size=1 << 62)
    spill = spill_chunk_indexes(writer, tmp_path)
    writer.start()
    channel = writer.register_channel(topic="t", message_encoding="json", schema_id=0)
    for chunk in range(3):
        writer.add_message(channel, log_time=chunk, data=b"{}", publish_time=chunk)
        writer.flush()  # type: ignore[no-untyped-call]
    assert vars(writer)["_Writer__chunk_indices"] is spill
    assert len(spill) == 3
    assert list(tmp_path.iterdir()) == []  # the spill file is unlinked from the start
    first = [record.data for record in spill]
    assert [record.data for record in spill] == first  # read twice, the same, in order
    writer.add_message(channel, log_time=3, data=b"{}", publish_time=3)
    writer.flush()  # type: ignore[no-untyped-call]
    assert [record.data for record in spill][:3] == first  # an append after a read goes last
    assert len(spill) == 4
    spill.close()


def test_a_writer_without_the_expected_index_list_is_refused(tmp_path: Path) -> None:
    class ChangedWriter:
        pass

    with pytest.raises(RuntimeError, match="_Writer__chunk_indices"):
        spill_chunk_indexes(ChangedWriter(), tmp_path)  # type: ignore[arg-type]
    writer = Writer(io.BytesIO())
    spill = spill_chunk_indexes(writer, tmp_path)
    with pytest.raises(RuntimeError, match="_Writer__chunk_indices"):
        spill_chunk_indexes(writer, tmp_path)  # already replaced: not an empty list
    spill.close()
