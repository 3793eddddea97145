"""The inference's oracle barrier on its own: when a tick waits for the oracle's status and
model, when it stops waiting, and when it asks for a missing model."""

from __future__ import annotations

from orthosis_services.inference.oracle_barrier import OracleBarrier

MS = 1_000_000


def test_barrier_waits_for_the_status_and_its_model_then_proceeds() -> None:
    barrier = OracleBarrier(enabled=True, wait_ns=5 * MS, warn_after_ns=1_000 * MS)
    assert barrier.check(0, 0).proceed  # nothing processed yet
    barrier.processed(0)
    assert not barrier.check(1 * MS, 0).proceed
    barrier.status(0, 1)  # the oracle updated after tick 0
    assert not barrier.check(2 * MS, 0).proceed  # ... but the model has not arrived
    verdict = barrier.check(2 * MS, 1)
    assert verdict.proceed
    assert verdict.events == ()


def test_barrier_times_out_once_and_stops_waiting_for_a_silent_oracle() -> None:
    barrier = OracleBarrier(enabled=True, wait_ns=5 * MS, warn_after_ns=1_000 * MS)
    barrier.processed(0)
    assert not barrier.check(0, 0).proceed
    assert barrier.deadline_ns() == 5 * MS
    timed_out = barrier.check(5 * MS, 0)
    assert timed_out.proceed
    assert [e.kind for e in timed_out.events] == ["oracle_wait_timeout"]
    for seq in range(1, 5):  # silent: no waiting, no more warnings
        barrier.processed(seq)
        assert barrier.check(10 * MS + seq, 0) == timed_out.__class__(True)
    barrier.status(4, 0)  # the oracle is back
    barrier.processed(5)
    assert not barrier.check(20 * MS, 0).proceed  # waits again
    barrier.status(5, 0)
    resumed = barrier.check(21 * MS, 0)
    assert resumed.proceed
    assert [e.kind for e in resumed.events] == ["oracle_resumed"]


def test_barrier_asks_for_a_missing_model_and_lockstep_never_gives_up() -> None:
    bounded = OracleBarrier(enabled=True, wait_ns=5 * MS, warn_after_ns=1_000 * MS)
    bounded.processed(0)
    bounded.status(0, 3)
    verdict = bounded.check(0, 2)
    assert not verdict.proceed
    verdict = bounded.check(5 * MS, 2)
    assert verdict.proceed
    assert verdict.fetch_model
    lockstep = OracleBarrier(enabled=True, wait_ns=None, warn_after_ns=1_000 * MS)
    lockstep.processed(0)
    assert not lockstep.check(0, 0).proceed
    warned = lockstep.check(2_000 * MS, 0)
    assert not warned.proceed
    assert [e.kind for e in warned.events] == ["oracle_wait_timeout"]
    assert lockstep.check(60_000 * MS, 0).events == ()  # warned once
    static = OracleBarrier(enabled=False, wait_ns=None, warn_after_ns=0)
    static.processed(0)
    assert static.check(0, 0).proceed


def test_an_oracle_late_again_and_again_is_warned_of_at_most_once_a_second() -> None:
    barrier = OracleBarrier(enabled=True, wait_ns=5 * MS, warn_after_ns=1_000 * MS)
    kinds: list[str] = []
    now = 0
    for seq in range(0, 80, 2):  # every other tick's status comes too late: 40 over 2 s
        barrier.processed(seq)
        barrier.check(now, 0)
        kinds += [e.kind for e in barrier.check(now + 5 * MS, 0).events]  # runs out
        barrier.status(seq, 0)
        barrier.processed(seq + 1)
        barrier.check(now + 10 * MS, 0)
        barrier.status(seq + 1, 0)  # in time
        kinds += [e.kind for e in barrier.check(now + 11 * MS, 0).events]
        now += 50 * MS
    # Warned at 0 s and at 1 s, each followed by its resumption; not 40 of each.
    assert kinds == ["oracle_wait_timeout", "oracle_resumed"] * 2
    assert barrier.timeouts == 40
