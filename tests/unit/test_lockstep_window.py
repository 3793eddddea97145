"""The lockstep gate's credit window: after the EMG reading completing tick T the gateway
waits for the motor command of tick T − W + 1, so at most W ticks are unanswered; W = 1 is
the one-tick handshake; a command that never comes is a timeout, not a hang."""

from __future__ import annotations

import threading

import pytest

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis_services.gateway.pacing import LockstepGate


class FakeClock:
    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


def test_with_a_window_of_w_the_first_w_minus_1_ticks_go_out_without_waiting() -> None:
    calls: list[float] = []
    gate = LockstepGate(calls.append, timeout_s=1.0, window=4)
    assert [gate.awaited_tick(t * TICK_PERIOD_NS) for t in range(6)] == [-3, -2, -1, 0, 1, 2]
    stop = threading.Event()
    for tick in range(3):
        assert gate.wait_for(gate.awaited_tick(tick * TICK_PERIOD_NS), stop) is True
    assert calls == []  # nothing was awaited, so the inbox was never polled


def test_the_gate_polls_until_the_awaited_command_arrives() -> None:
    gate: LockstepGate
    arrivals = iter([0, 1, 2])

    def dispatch(_timeout_s: float) -> None:
        gate.seen(next(arrivals))

    gate = LockstepGate(dispatch, timeout_s=1.0, window=2)
    stop = threading.Event()
    awaited = gate.awaited_tick(3 * TICK_PERIOD_NS)  # tick 3 completed: wait for tick 2
    assert awaited == 2
    assert gate.wait_for(awaited, stop) is True
    assert gate.highest_seq == 2
    assert not gate.needs_wait(3 * TICK_PERIOD_NS)  # already waited for that tick
    assert gate.needs_wait(4 * TICK_PERIOD_NS)


def test_a_command_that_never_comes_times_out_and_stop_wins() -> None:
    clock = FakeClock()

    def dispatch(timeout_s: float) -> None:
        clock.now_s += timeout_s

    gate = LockstepGate(dispatch, timeout_s=0.5, clock_s=clock, window=8)
    assert gate.wait_for(5, threading.Event()) is False
    stop = threading.Event()
    stop.set()
    assert gate.wait_for(5, stop) is None


def test_a_window_below_one_tick_is_refused() -> None:
    with pytest.raises(ValueError, match="at least 1 tick"):
        LockstepGate(lambda _t: None, timeout_s=1.0, window=0)
