"""The launcher's state directory: models, recordings and per-run logs in one place.

Layout (default ``$XDG_STATE_HOME/orthosis``, i.e. ``~/.local/state/orthosis``)::

    models/default-seed<S>.json     the model trained from the simulated calibration
    recordings/<devices>_<UTC>.mcap  one file per recorder start
    logs/<run>/<service>.log         each child's stdout and stderr, restarts appended
    logs/<run>/launcher.log          the launcher's own log
    logs/<run>/pids.json             the running children (for an operator after a crash)
    logs/latest -> <run>
    ports/<device>.tty               the emulated devices' serial ports (links to their ptys)
"""

from __future__ import annotations

import datetime
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path


def default_state_dir() -> Path:
    """``$XDG_STATE_HOME/orthosis``, else ``~/.local/state/orthosis`` (XDG base directories:
    state that persists across runs but is not worth backing up like data)."""
    base = os.environ.get("XDG_STATE_HOME")
    root = Path(base) if base and Path(base).is_absolute() else Path.home() / ".local" / "state"
    return root / "orthosis"


def run_id(started: datetime.datetime, pid: int) -> str:
    return f"{started.astimezone(datetime.UTC):%Y%m%dT%H%M%SZ}-{pid}"


@dataclass(frozen=True)
class StateLayout:
    root: Path
    models: Path
    recordings: Path
    run_logs: Path

    @classmethod
    def create(cls, root: Path, run: str) -> StateLayout:
        """Create the directories (raises ``OSError`` if it cannot) and point
        ``logs/latest`` at this run."""
        root = root.expanduser().resolve()
        layout = cls(root, root / "models", root / "recordings", root / "logs" / run)
        for directory in (layout.models, layout.recordings, layout.run_logs):
            directory.mkdir(parents=True, exist_ok=True)
        latest = root / "logs" / "latest"
        temporary = latest.with_name(f".latest-{run}")
        temporary.unlink(missing_ok=True)
        temporary.symlink_to(run, target_is_directory=True)
        temporary.replace(latest)  # atomic: never a moment without "latest"
        return layout

    @property
    def ports(self) -> Path:
        """Where the device emulator puts each device's serial port (it creates the folder)."""
        return self.root / "ports"

    def write_pids(self, pids: Mapping[str, int]) -> None:
        path = self.run_logs / "pids.json"
        temporary = path.with_suffix(".tmp")
        temporary.write_text(json.dumps(dict(pids), indent=1, sort_keys=True) + "\n")
        temporary.replace(path)
