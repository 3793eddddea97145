"""The file under an MCAP writer: every write lands whole or raises, and the end of the last
whole write is remembered, so that a write the disk refused (ENOSPC) can be cut off and the
file ends on a record boundary — readable up to there, and closable with a few bytes."""

from __future__ import annotations

import os
from pathlib import Path

from mcap.opcode import Opcode

_CHUNK = bytes([Opcode.CHUNK])


class FileSink:
    """A write-only binary stream over a file descriptor, unbuffered (the MCAP writer hands
    it whole records). Not thread-safe: one writer thread owns it."""

    def __init__(self, path: Path, descriptor: int) -> None:
        self.path = path
        self._descriptor = descriptor
        self._offset = 0  # where the last whole write ended
        #: Chunk records that reached the file whole: their messages are on disk.
        self.chunks_written = 0

    @classmethod
    def create(cls, path: Path) -> FileSink:
        """Create ``path`` exclusively (``FileExistsError`` if taken)."""
        return cls(path, os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        done = 0
        while done < len(view):  # os.write may write less than asked (and raises when full)
            done += os.write(self._descriptor, view[done:])
        self._offset += len(data)
        if data[:1] == _CHUNK:
            self.chunks_written += 1
        return len(data)

    def tell(self) -> int:
        return self._offset

    def flush(self) -> None:
        """Nothing is buffered here: every write is with the OS once it returns."""

    def cut_back(self) -> None:
        """Drop whatever a failed write left after the last whole one (a truncation frees
        space, never needs any)."""
        os.ftruncate(self._descriptor, self._offset)
        os.lseek(self._descriptor, self._offset, os.SEEK_SET)

    def close(self) -> None:
        if self._descriptor >= 0:
            descriptor, self._descriptor = self._descriptor, -1
            os.close(descriptor)
