"""The process group ``orthosis up`` is built on, with real processes: a dying child is
restarted with a growing back-off (or reported once without restarts), and stopping
terminates every child, killing those that ignore SIGTERM."""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path

from orthosis_services.launcher.process_group import (
    ChildExit,
    ChildRestart,
    ChildSpec,
    ProcessGroup,
    RestartPolicy,
    SupervisionEvent,
)
from tests.integration.launcher_harness import process_exists


def python_child(tmp_path: Path, name: str, code: str, *, stop_phase: int = 0) -> ChildSpec:
    return ChildSpec(name, (sys.executable, "-c", code), tmp_path / f"{name}.log", stop_phase)


def supervise_until(
    group: ProcessGroup, wanted: Callable[[list[SupervisionEvent]], bool], timeout_s: float = 30.0
) -> list[SupervisionEvent]:
    seen: list[SupervisionEvent] = []
    deadline = time.monotonic() + timeout_s
    while not wanted(seen):
        assert time.monotonic() < deadline, f"supervision saw only {seen}"
        seen += group.supervise()
        time.sleep(0.01)  # polling interval of the supervisor under test, not synchronisation
    return seen


def wait_for_text(path: Path, text: str, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not (path.exists() and text in path.read_text(errors="replace")):
        assert time.monotonic() < deadline, f"{text!r} never appeared in {path}"
        time.sleep(0.01)


def test_a_dying_child_is_restarted_with_a_growing_back_off(tmp_path: Path) -> None:
    policy = RestartPolicy(initial_backoff_s=0.05, max_backoff_s=0.1, stable_after_s=60.0)
    group = ProcessGroup([python_child(tmp_path, "crasher", "raise SystemExit(3)")], policy=policy)
    group.start()
    events = supervise_until(group, lambda seen: len(seen) >= 6)
    exits = [event for event in events if isinstance(event, ChildExit)]
    restarts = [event for event in events if isinstance(event, ChildRestart)]
    assert [event.exit_code for event in exits[:3]] == [3, 3, 3]
    assert [event.restart_in_s for event in exits[:3]] == [0.05, 0.1, 0.1]  # doubles, capped
    assert [event.restarts for event in restarts[:2]] == [1, 2]
    assert (tmp_path / "crasher.log").read_text().count("starting crasher") >= 3
    group.stop(timeout_s=5.0)


def test_without_restarts_a_dead_child_is_reported_once(tmp_path: Path) -> None:
    group = ProcessGroup(
        [python_child(tmp_path, "once", "raise SystemExit(4)")],
        policy=RestartPolicy(enabled=False),
    )
    group.start()
    [event] = supervise_until(group, lambda seen: len(seen) >= 1)
    assert isinstance(event, ChildExit)
    assert event.restart_in_s is None
    assert group.supervise() == []
    assert group.stop(timeout_s=5.0) == {"once": 4}


def test_stop_terminates_then_kills_stragglers(tmp_path: Path) -> None:
    stubborn = (
        "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
        "print('ignoring', 'SIGTERM', flush=True); time.sleep(120)"
    )
    polite = "import time; print('going', 'to sleep', flush=True); time.sleep(120)"
    group = ProcessGroup(
        [
            python_child(tmp_path, "stubborn", stubborn, stop_phase=0),
            python_child(tmp_path, "polite", polite, stop_phase=1),
        ]
    )
    group.start()
    # Texts that the logged command lines do not contain: the children printed them.
    wait_for_text(tmp_path / "stubborn.log", "ignoring SIGTERM")
    wait_for_text(tmp_path / "polite.log", "going to sleep")
    pids = group.pids()
    codes = group.stop(timeout_s=0.5)
    assert codes == {"stubborn": -signal.SIGKILL, "polite": -signal.SIGTERM}
    assert group.pids() == {}
    for pid in pids.values():
        assert not process_exists(pid)
