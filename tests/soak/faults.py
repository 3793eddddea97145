"""Faults a soak injects into a running ``orthosis up``, by service name (pids from the
launcher's ``pids.json``): kill -9 of one or two services, a freeze (SIGSTOP, then SIGCONT),
and CPU starvation (SIGSTOP/SIGCONT in a duty cycle: the process runs a sliver of every
period, as under a starved scheduler, on any kernel and without cgroup rights)."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

FaultKind = Literal["kill", "freeze", "starve"]
STARVE_PERIOD_S = 0.1
STARVE_RUN_S = 0.005  # 5 % of the CPU at best


@dataclass(frozen=True)
class Fault:
    kind: FaultKind
    services: tuple[str, ...]
    seconds: float = 0.0  # how long a freeze or a starvation lasts

    def describe(self) -> str:
        what = " + ".join(self.services)
        return f"{self.kind} {what}" + (f" for {self.seconds:g} s" if self.seconds else "")


@dataclass
class Injection:
    """One fault as it happened: wall-clock nanoseconds of its start and its end (a kill
    ends at once; a freeze when the process is continued)."""

    fault: Fault
    pids: dict[str, int]
    started_ns: int
    ended_ns: int = 0
    figures: dict[str, object] = field(default_factory=dict)


def inject(fault: Fault, pids: Callable[[], dict[str, int]]) -> Injection:
    """Apply ``fault`` now (blocking through a freeze or a starvation)."""
    current = pids()
    targets = {service: current[service] for service in fault.services}
    injection = Injection(fault, targets, time.time_ns())
    if fault.kind == "kill":
        for pid in targets.values():
            _signal(pid, signal.SIGKILL)
    elif fault.kind == "freeze":
        for pid in targets.values():
            _signal(pid, signal.SIGSTOP)
        try:
            time.sleep(fault.seconds)
        finally:
            for pid in targets.values():
                _signal(pid, signal.SIGCONT)
    else:
        _starve(list(targets.values()), fault.seconds)
    injection.ended_ns = time.time_ns()
    return injection


def _starve(pids: list[int], seconds: float) -> None:
    stopped = threading.Event()
    deadline = time.monotonic() + seconds
    try:
        while time.monotonic() < deadline:
            for pid in pids:
                _signal(pid, signal.SIGSTOP)
            stopped.wait(STARVE_PERIOD_S - STARVE_RUN_S)
            for pid in pids:
                _signal(pid, signal.SIGCONT)
            stopped.wait(STARVE_RUN_S)
    finally:
        for pid in pids:
            _signal(pid, signal.SIGCONT)


def _signal(pid: int, number: signal.Signals) -> None:
    with contextlib.suppress(ProcessLookupError):  # already gone: the fault found it dead
        os.kill(pid, number)
