"""What an earlier ``orthosis up`` with the same state directory left: is its launcher still
running, and are any of its services? Read from ``logs/latest`` (the run's directory is
named ``<UTC start>-<launcher pid>``) and that run's ``pids.json``.

A pid is taken for that process only while its command line still names it, so a pid the
system reused for something else is never signalled."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

_LAUNCHER_MARK = b"orthosis"
_SERVICE_MARK = b"orthosis_services."


@dataclass(frozen=True)
class PreviousInstance:
    run: Path
    launcher_pid: int
    launcher_running: bool
    services_running: dict[str, int]  # name → pid, of those still running


def find_previous(state_root: Path, proc: Path = Path("/proc")) -> PreviousInstance | None:
    """The last run recorded under ``state_root``, or None if there is none to read."""
    latest = state_root / "logs" / "latest"
    try:
        run = latest.resolve(strict=True)
        pid = int(run.name.rsplit("-", 1)[1])
    except (OSError, IndexError, ValueError):
        return None
    try:
        recorded = json.loads((run / "pids.json").read_text())
    except (OSError, ValueError):
        recorded = {}
    services = {
        str(name): int(service_pid)
        for name, service_pid in (recorded.items() if isinstance(recorded, dict) else [])
        if isinstance(service_pid, int) and _runs(service_pid, _SERVICE_MARK + name.encode(), proc)
    }
    return PreviousInstance(run, pid, _runs(pid, _LAUNCHER_MARK, proc), services)


def stop_services(services: dict[str, int], timeout_s: float = 5.0) -> list[str]:
    """SIGTERM each (the motor bridge holds the motor on its way out), SIGKILL what is left
    after ``timeout_s``; the names of those that had to be killed."""
    for pid in services.values():
        _signal(pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(_alive(pid) for pid in services.values()):
        time.sleep(0.05)
    killed = [name for name, pid in services.items() if _alive(pid)]
    for name in killed:
        _signal(services[name], signal.SIGKILL)
    return killed


def _runs(pid: int, mark: bytes, proc: Path) -> bool:
    """True while ``pid`` runs and its command line contains ``mark`` (not a zombie)."""
    if pid == os.getpid():
        return False
    try:
        status = (proc / str(pid) / "stat").read_text()
        command = (proc / str(pid) / "cmdline").read_bytes()
    except OSError:
        return False
    return status.rsplit(")", 1)[1].split()[0] != "Z" and mark in command


def _alive(pid: int) -> bool:
    return _runs(pid, b"", Path("/proc"))


def _signal(pid: int, number: signal.Signals) -> None:
    with contextlib.suppress(ProcessLookupError):  # it ended meanwhile
        os.kill(pid, number)
