"""A small tmpfs a test mounts for itself (root only): a disk that fills up, or that goes
read-only. Unmounted at the end, lazily if something still holds it."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest


def mount(arguments: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["mount", *arguments], check=False, capture_output=True, text=True)


@contextmanager
def mounted_tmpfs(mount_point: Path, size: str, *, why: str) -> Iterator[Path]:
    """A tmpfs of ``size`` (mount's syntax) at ``mount_point`` (created); the test is
    skipped, saying ``why`` it needs one, when not root or when mounting fails."""
    if os.geteuid() != 0:
        pytest.skip(f"{why} needs root")
    mount_point.mkdir()
    mounted = mount(["-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mount_point)])
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    try:
        yield mount_point
    finally:
        mount(["-o", "remount,rw", str(mount_point)])  # a read-only one unmounts too
        if subprocess.run(["umount", str(mount_point)], check=False).returncode != 0:
            subprocess.run(["umount", "-l", str(mount_point)], check=False)
