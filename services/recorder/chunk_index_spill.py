"""The MCAP writer's chunk indexes kept on disk instead of in memory.

mcap's ``Writer`` keeps one ``ChunkIndex`` object per chunk until ``finish`` writes them to
the summary: about 4.7 KB of Python objects per chunk at 32 channels, measured. A recorder
closes about ten chunks a second at four devices, so an unrotated recording grew the
recorder by some 170 MB an hour. Here each index is serialised as it comes (a few hundred
bytes) into an anonymous temporary file beside the recording, and read back, in order, when
the summary is written: the file's bytes are those the writer writes on its own."""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path

from mcap.data_stream import RecordBuilder
from mcap.records import ChunkIndex
from mcap.writer import Writer

_LENGTH_BYTES = 4


class SerialisedRecord:
    """A record already in its wire form; it writes itself into a builder as it is."""

    def __init__(self, data: bytes) -> None:
        self.data = data

    def write(self, builder: RecordBuilder) -> None:
        builder.write(self.data)


class SpilledChunkIndexes:
    """Stands in for the writer's list of chunk indexes: ``append`` serialises one to the
    spill file, iteration yields them back in order. Not thread-safe (the writer's thread
    owns it, as it owns the writer). ``OSError`` from either if the disk refuses."""

    def __init__(self, directory: Path) -> None:
        # Unlinked at once: nothing is left behind, even after a SIGKILL. It lives as long as
        # the recording file does, so no context manager: ``close`` ends it.
        self._file = tempfile.TemporaryFile(dir=directory, prefix=".chunk-indexes-")  # noqa: SIM115
        self._count = 0

    def __len__(self) -> int:
        return self._count

    def append(self, index: ChunkIndex) -> None:
        builder = RecordBuilder()
        index.write(builder)
        data: bytes = builder.end()  # type: ignore[no-untyped-call]  # mcap lacks "-> bytes"
        self._file.write(len(data).to_bytes(_LENGTH_BYTES, "little") + data)
        self._count += 1

    def __iter__(self) -> Iterator[SerialisedRecord]:
        self._file.flush()
        self._file.seek(0)
        try:
            for _ in range(self._count):
                length = int.from_bytes(self._file.read(_LENGTH_BYTES), "little")
                yield SerialisedRecord(self._file.read(length))
        finally:
            self._file.seek(0, 2)  # appends go on at the end

    def close(self) -> None:
        self._file.close()


def spill_chunk_indexes(writer: Writer, directory: Path) -> SpilledChunkIndexes:
    """Make ``writer`` keep its chunk indexes in a spill file in ``directory``; before any
    chunk is written. This replaces a private attribute of mcap's writer (mcap 1.6: the
    writer has no option for it), so it checks that the attribute is what it expects and
    fails loudly otherwise — an mcap upgrade that changes it is caught by the recorder's
    tests rather than silently keeping the indexes in memory again."""
    attribute = "_Writer__chunk_indices"
    current = getattr(writer, attribute, None)
    if not isinstance(current, list) or current:
        raise RuntimeError(
            f"mcap's Writer has no empty {attribute} list (mcap changed?): "
            "cannot keep its chunk indexes on disk"
        )
    spill = SpilledChunkIndexes(directory)
    setattr(writer, attribute, spill)
    return spill
