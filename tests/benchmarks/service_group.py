"""The pipeline services a benchmark runs, as one process group that never restarts a child
(a crash must spoil the measurement, not be hidden by a restart)."""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from orthosis_services.launcher.process_group import ChildSpec, ProcessGroup, RestartPolicy


def service_group(
    children: Mapping[str, Sequence[str]], common: Sequence[str], logs: Path, log_suffix: str = ""
) -> ProcessGroup:
    """``python -m orthosis_services.<name> *common *own`` for each ``name: own`` of
    ``children``, each logging to ``logs / f"{name}{log_suffix}.log"``."""
    return ProcessGroup(
        [
            ChildSpec(
                name,
                (sys.executable, "-m", f"orthosis_services.{name}", *common, *own),
                logs / f"{name}{log_suffix}.log",
            )
            for name, own in children.items()
        ],
        policy=RestartPolicy(enabled=False),
    )
