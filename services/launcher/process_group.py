"""A group of child OS processes: started with their output in log files, supervised (a child
that dies unexpectedly is restarted after a growing back-off) and stopped in phases (SIGTERM,
a bounded wait, then SIGKILL for the stragglers).

No Zenoh here: the group only knows processes. It is driven from one thread — the caller
calls ``supervise()`` periodically and acts on the ``ChildExit``/``ChildRestart`` it returns.
"""

from __future__ import annotations

import contextlib
import datetime
import logging
import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from orthosis_services.bus.lifeline import LIFELINE_FD, LIFELINE_GRACE_S

logger = logging.getLogger(__name__)

LIFELINE_GRACE_PER_PHASE_S = 0.5


@dataclass(frozen=True)
class ChildSpec:
    """How to run one child. Lower ``stop_phase`` stops first (sources before sinks)."""

    name: str
    argv: tuple[str, ...]
    log_path: Path
    stop_phase: int = 0


@dataclass(frozen=True)
class RestartPolicy:
    """Restart a child that died unexpectedly after ``initial_backoff_s``, doubling up to
    ``max_backoff_s`` for each further death; a child that had run ``stable_after_s`` starts
    over at the initial back-off. ``enabled=False`` leaves dead children dead."""

    enabled: bool = True
    initial_backoff_s: float = 1.0
    max_backoff_s: float = 30.0
    stable_after_s: float = 60.0


@dataclass(frozen=True)
class ChildExit:
    """A child died without being asked to; ``restart_in_s`` is None if it stays dead."""

    name: str
    pid: int
    exit_code: int
    ran_s: float
    restart_in_s: float | None


@dataclass(frozen=True)
class ChildRestart:
    name: str
    pid: int
    restarts: int


SupervisionEvent = ChildExit | ChildRestart


@dataclass
class _Child:
    spec: ChildSpec
    process: subprocess.Popen[bytes] | None = None
    started_at: float = 0.0
    restarts: int = 0
    backoff_s: float = 0.0
    restart_at: float | None = None
    exit_noticed: bool = False
    exit_codes: list[int] = field(default_factory=list)


class ProcessGroup:
    """Children by name. Not thread-safe: use it from the thread that created it."""

    def __init__(
        self,
        specs: Sequence[ChildSpec],
        *,
        environment: Mapping[str, str] | None = None,
        policy: RestartPolicy = RestartPolicy(),
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        names = [spec.name for spec in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"child names must be unique: {names}")
        self._children = {spec.name: _Child(spec) for spec in specs}
        self._environment = dict(os.environ if environment is None else environment)
        # Children's output goes to files, so make sure it reaches them as it happens.
        self._environment.setdefault("PYTHONUNBUFFERED", "1")
        self._policy = policy
        self._clock = clock
        self._stopping = False
        # The lifeline (``orthosis_services.bus.lifeline``): every child gets the read end;
        # the write end lives as long as this process does, and dies with it however it dies.
        self._lifeline, self._lifeline_writer = os.pipe()

    @property
    def names(self) -> list[str]:
        return list(self._children)

    def start(self, names: Iterable[str] | None = None) -> None:
        """Start the named children (all by default) that are not running."""
        for name in self.names if names is None else names:
            child = self._children[name]
            if child.process is None or child.process.poll() is not None:
                self._spawn(child)

    def pids(self) -> dict[str, int]:
        """Running children's process ids."""
        return {
            name: child.process.pid
            for name, child in self._children.items()
            if child.process is not None and child.process.poll() is None
        }

    def exit_code(self, name: str) -> int | None:
        """The child's exit code if it has exited (and not been restarted), else None."""
        process = self._children[name].process
        return None if process is None else process.poll()

    def log_path(self, name: str) -> Path:
        return self._children[name].spec.log_path

    def supervise(self) -> list[SupervisionEvent]:
        """Notice children that died since the last call and restart those whose back-off
        has passed; return what happened, oldest first."""
        events: list[SupervisionEvent] = []
        if self._stopping:
            return events
        now = self._clock()
        for child in self._children.values():
            process = child.process
            if process is not None and not child.exit_noticed:
                code = process.poll()
                if code is not None:
                    events.append(self._died(child, code, now))
            if child.restart_at is not None and now >= child.restart_at:
                child.restart_at = None
                try:
                    self._spawn(child)
                except OSError as error:
                    # Cannot even start it (disk full?): try again later, as if it had died.
                    child.backoff_s = min(child.backoff_s * 2.0, self._policy.max_backoff_s)
                    child.restart_at = now + child.backoff_s
                    logger.error("cannot restart %s: %s", child.spec.name, error)
                    continue
                child.restarts += 1
                assert child.process is not None
                events.append(ChildRestart(child.spec.name, child.process.pid, child.restarts))
        return events

    def stop(self, timeout_s: float) -> dict[str, int]:
        """Stop every child, phase by phase: SIGTERM the phase, wait up to ``timeout_s`` for
        it, SIGKILL what is left. Return each child's exit code (-9 when killed); children
        that were never started or had died already report their last code."""
        self._stopping = True
        codes: dict[str, int] = {}
        for phase in sorted({child.spec.stop_phase for child in self._children.values()}):
            members = [c for c in self._children.values() if c.spec.stop_phase == phase]
            codes.update(self._stop_phase(members, timeout_s))
        return codes

    def _stop_phase(self, members: list[_Child], timeout_s: float) -> dict[str, int]:
        running = [c for c in members if c.process is not None and c.process.poll() is None]
        for child in running:
            assert child.process is not None
            logger.info("stopping %s (pid %d)", child.spec.name, child.process.pid)
            _signal(child.process, signal.SIGTERM)
        deadline = self._clock() + timeout_s
        codes: dict[str, int] = {}
        for child in members:
            process = child.process
            if process is None:
                if child.exit_codes:
                    codes[child.spec.name] = child.exit_codes[-1]
                continue
            try:
                codes[child.spec.name] = process.wait(max(deadline - self._clock(), 0.0))
            except subprocess.TimeoutExpired:
                logger.warning(
                    "%s (pid %d) did not stop within %g s: killing it",
                    child.spec.name, process.pid, timeout_s,
                )  # fmt: skip
                _signal(process, signal.SIGKILL)
                process.wait()
                codes[child.spec.name] = -signal.SIGKILL
            child.restart_at = None
        return codes

    def _died(self, child: _Child, code: int, now: float) -> ChildExit:
        assert child.process is not None
        ran_s = now - child.started_at
        child.exit_noticed = True
        child.exit_codes.append(code)
        restart_in_s: float | None = None
        if self._policy.enabled:
            policy = self._policy
            if ran_s >= policy.stable_after_s or child.backoff_s == 0.0:
                child.backoff_s = policy.initial_backoff_s
            else:
                child.backoff_s = min(child.backoff_s * 2.0, policy.max_backoff_s)
            restart_in_s = child.backoff_s
            child.restart_at = now + restart_in_s
        return ChildExit(child.spec.name, child.process.pid, code, ran_s, restart_in_s)

    def _spawn(self, child: _Child) -> None:
        spec = child.spec
        spec.log_path.parent.mkdir(parents=True, exist_ok=True)
        with spec.log_path.open("ab") as log:
            stamp = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
            log.write(f"=== {stamp} starting {spec.name}: {' '.join(spec.argv)}\n".encode())
            log.flush()
            environment = {
                **self._environment,
                LIFELINE_FD: str(self._lifeline),
                # Later stop phases outlive earlier ones here too (the motor bridge the
                # classifier, the recorder everyone).
                LIFELINE_GRACE_S: str(LIFELINE_GRACE_PER_PHASE_S * spec.stop_phase),
            }
            child.process = subprocess.Popen(
                spec.argv,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=environment,
                pass_fds=(self._lifeline,),
                # A process group of its own: a Ctrl-C in the terminal reaches the launcher
                # only, which then stops the children in order instead of all at once.
                process_group=0,
            )
        child.started_at = self._clock()
        child.exit_noticed = False
        logger.info("started %s (pid %d), log %s", spec.name, child.process.pid, spec.log_path)


def _signal(process: subprocess.Popen[bytes], signum: signal.Signals) -> None:
    # It may have exited between poll() and the signal.
    with contextlib.suppress(ProcessLookupError):
        process.send_signal(signum)
