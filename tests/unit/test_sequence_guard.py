"""The inbox's sequence guard: duplicates, reordering and time going back are refused; a
message advances its stream only once its handler accepted it; a restarted source is followed."""

from __future__ import annotations

from orthosis_services import bus


def accept(
    guard: bus.SequenceGuard, stream: str, seq: int, sensor_time_ns: int | None, at_ns: int
) -> bus.SequenceViolation | None:
    """What the inbox does with a message its handler accepts: check, then commit."""
    violation = guard.check(stream, seq, sensor_time_ns, at_ns)
    if violation is None:
        guard.commit(stream, seq, sensor_time_ns, at_ns)
    return violation


def test_sequence_guard_rejects_duplicates_reordering_and_time_going_back() -> None:
    guard = bus.SequenceGuard()
    assert accept(guard, "k", 5, 50, 0) is None
    assert accept(guard, "k", 7, 70, 1) is None  # a gap: lossy topics drop samples
    duplicate = accept(guard, "k", 7, 70, 2)
    assert duplicate is not None
    assert duplicate.reason == "duplicate_seq"
    reordered = accept(guard, "k", 6, 60, 3)
    assert reordered is not None
    assert reordered.reason == "out_of_order_seq"
    backwards = accept(guard, "k", 8, 10, 4)
    assert backwards is not None
    assert backwards.reason == "time_went_backwards"
    assert accept(guard, "other", 1, 0, 5) is None  # streams are independent
    assert accept(guard, "k", 8, 80, 6) is None


def test_sequence_guard_advances_only_on_commit() -> None:
    guard = bus.SequenceGuard()
    assert accept(guard, "k", 5, 50, 0) is None
    assert guard.check("k", 6, 60, 1) is None  # checked, but its handler refused it
    assert guard.check("k", 6, 60, 2) is None  # so the resend is no duplicate
    guard.commit("k", 6, 60, 2)
    duplicate = guard.check("k", 6, 60, 3)
    assert duplicate is not None
    assert duplicate.reason == "duplicate_seq"
    assert guard.check("k", 5, 50, 4) is not None  # older than the committed one


def test_sequence_guard_follows_a_restarted_source() -> None:
    guard = bus.SequenceGuard(resync_after_s=1.0, restart_run=3)
    assert accept(guard, "k", 1000, None, 0) is None
    assert accept(guard, "k", 0, None, 1) is not None
    assert accept(guard, "k", 1, None, 2) is not None
    assert accept(guard, "k", 2, None, 3) is None  # three in a row: a new numbering
    assert accept(guard, "k", 3, None, 4) is None
    assert accept(guard, "k", 1, None, 5) is not None  # the new numbering holds
    # After a silence longer than resync_after_s, any seq starts the stream again.
    assert accept(guard, "k", 0, None, 5 + 1_000_000_001) is None


def test_a_refused_first_message_of_a_new_numbering_can_be_resent() -> None:
    guard = bus.SequenceGuard(resync_after_s=1.0, restart_run=2)
    assert accept(guard, "k", 1000, None, 0) is None
    assert guard.check("k", 0, None, 2_000_000_000) is None  # after a silence; refused
    assert accept(guard, "k", 0, None, 2_000_000_001) is None  # its resend
    assert accept(guard, "k", 1, None, 2_000_000_002) is None
    assert accept(guard, "k", 0, None, 2_000_000_003) is not None  # the new numbering holds


def test_repeated_duplicates_never_look_like_a_restart() -> None:
    guard = bus.SequenceGuard(restart_run=2)
    accept(guard, "k", 10, None, 0)
    assert all(accept(guard, "k", 10, None, t) is not None for t in range(1, 50))


def test_unchecked_topics_pass_a_repeated_seq_and_the_others_stay_checked() -> None:
    # The control plane's inbox: a watchdog hold repeats the last intent's seq on
    # motor/command, and the status must show that hold; intents stay ordered.
    guard = bus.UncheckedTopics(frozenset({"motor/command"}))
    assert accept(guard, "orthosis/d1/motor/command", 7, 70, 0) is None
    assert accept(guard, "orthosis/d1/motor/command", 7, 70, 1) is None
    assert accept(guard, "orthosis/d1/intent", 7, 70, 2) is None
    duplicate = accept(guard, "orthosis/d1/intent", 7, 70, 3)
    assert duplicate is not None
    assert duplicate.reason == "duplicate_seq"
