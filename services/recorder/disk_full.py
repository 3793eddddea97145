"""The recorder while its disk refuses writes (full, or gone read-only): what was lost is
counted per key, and a new file is tried only once the directory has room again, with a
back-off between failed tries."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

FIRST_RETRY_S = 0.5
LONGEST_RETRY_S = 30.0


def free_bytes(directory: Path) -> int:
    """Free bytes where the recording goes (0 if even that cannot be asked)."""
    try:
        return shutil.disk_usage(directory).free
    except OSError:
        return 0


@dataclass
class Suspension:
    """One stretch without a file: since when (monotonic ns), why, and what it dropped.

    ``resume_bytes``: the free space that makes a new file worth trying (enough for a few
    chunks, so that the recorder does not strew the disk with files of one header each).
    """

    since_ns: int
    reason: str
    directory: Path
    resume_bytes: int
    #: Messages lost per key: those of the refused chunk, then every one arriving since.
    dropped: dict[str, int] = field(default_factory=dict)
    _retry_s: float = FIRST_RETRY_S
    _next_try_ns: int = 0

    @property
    def dropped_total(self) -> int:
        return sum(self.dropped.values())

    def drop(self, counts: dict[str, int]) -> None:
        for key, count in counts.items():
            self.dropped[key] = self.dropped.get(key, 0) + count

    def worth_trying(self, now_ns: int, free: Callable[[Path], int] = free_bytes) -> bool:
        return now_ns >= self._next_try_ns and free(self.directory) >= self.resume_bytes

    def failed_again(self, now_ns: int, reason: str) -> None:
        """A new file could not be started: wait longer before the next try."""
        self.reason = reason
        self._next_try_ns = now_ns + round(self._retry_s * 1e9)
        self._retry_s = min(self._retry_s * 2, LONGEST_RETRY_S)
