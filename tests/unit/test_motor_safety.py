"""The motor bridge's safety logic, without Zenoh: watchdog by wall and sensor time, the
override, model-version acceptance, intents held for a version not announced yet, and motion
limits."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from orthosis.intents import Intent, MotorCommand
from orthosis.wire.messages import IntentMessage, Override
from orthosis_services.motor_bridge.behaviour import Behaviour, Outcome
from orthosis_services.motor_bridge.held_intents import MAX_HELD_INTENTS
from orthosis_services.motor_bridge.motion_limits import MotionLimits, SafetySettings
from orthosis_services.motor_bridge.motor_driver import MotorReading
from orthosis_services.motor_bridge.override_origins import OVERRIDE_ORIGINS, OverrideOrigin
from orthosis_services.motor_bridge.safety import MotorSafety
from tests.message_builders import intent_message

MS = 1_000_000
TIMEOUT = 100 * MS
RETRACT, EXTEND = MotorCommand.RETRACT_TENDON, MotorCommand.EXTEND_TENDON


def override_message(seq: int, *, pressed: bool) -> Override:
    return Override(device="d1", seq=seq, pressed=pressed, wall_time_ns=0)


def send(safety: MotorSafety, message: IntentMessage, now_ns: int) -> Outcome:
    return safety.intent(message, received_ns=now_ns, now_ns=now_ns)


def kinds(outcome: Outcome) -> list[str]:
    return [event.kind for event in outcome.events]


def only(outcomes: tuple[Outcome, ...]) -> Outcome:
    """The one outcome of a step that can give several (none: nothing happened)."""
    assert len(outcomes) <= 1, outcomes
    return outcomes[0] if outcomes else Outcome()


@pytest.fixture
def safety() -> MotorSafety:
    return MotorSafety(SafetySettings(watchdog_timeout_s=0.1), model_version=1)


def test_held_until_the_first_intent(safety: MotorSafety) -> None:
    assert safety.behaviour == Behaviour(EXTEND, "watchdog", hold=True)
    assert only(safety.tick(10_000 * MS)).decision is None  # nothing to expire yet


def test_commands_follow_the_paper_rule(safety: MotorSafety) -> None:
    expected = [
        (Intent.RELAX, EXTEND),  # the stream starts with "extend tendon"
        (Intent.OPEN, RETRACT),
        (Intent.RELAX, RETRACT),
        (Intent.CLOSE, EXTEND),
        (Intent.RELAX, EXTEND),
    ]
    for seq, (intent, command) in enumerate(expected, start=1):
        outcome = send(safety, intent_message(seq, intent), seq * 10 * MS)
        assert outcome.rejection is None
        assert outcome.decision is not None
        assert outcome.decision.behaviour == Behaviour(command, "classifier", hold=False)
        assert outcome.decision.seq == seq
        assert outcome.decision.sensor_time_ns == seq * 10 * MS
        assert outcome.decision.model_version == 1


def test_first_intent_releases_the_start_hold(safety: MotorSafety) -> None:
    assert kinds(send(safety, intent_message(1, Intent.OPEN), 0)) == ["watchdog_release"]
    assert kinds(send(safety, intent_message(2, Intent.OPEN), 10 * MS)) == []


def test_wall_time_watchdog_holds_and_the_next_intent_releases(safety: MotorSafety) -> None:
    send(safety, intent_message(1, Intent.OPEN), 0)
    assert only(safety.tick(TIMEOUT)).decision is None  # exactly the timeout: still fine
    held = only(safety.tick(TIMEOUT + 1))
    assert held.decision is not None
    assert held.decision.behaviour == Behaviour(RETRACT, "watchdog", hold=True)
    assert held.decision.seq == 1  # refers to the last intent seen
    assert kinds(held) == ["watchdog_hold"]
    assert held.events[0].details["clock"] == "wall_time"
    assert only(safety.tick(TIMEOUT + 50 * MS)).decision is None  # one hold, not one per tick
    # The classifier resumes from its previous command: relax repeats "retract". (The next
    # intent is of a tick as recent as its arrival: intents came back, not a backlog.)
    resumed = send(safety, intent_message(50, Intent.RELAX), 500 * MS)
    assert resumed.decision is not None
    assert resumed.decision.behaviour == Behaviour(RETRACT, "classifier", hold=False)
    assert kinds(resumed) == ["watchdog_release"]


def test_the_watchdog_deadline_is_where_the_tick_holds(safety: MotorSafety) -> None:
    # The service wakes at this deadline, so a lost link holds at the timeout exactly.
    before = safety.watchdog_deadline_ns
    send(safety, intent_message(1, Intent.OPEN), 7 * MS)
    deadline = safety.watchdog_deadline_ns
    assert before is None  # nothing to watch before the first intent
    assert deadline == 7 * MS + TIMEOUT
    assert only(safety.tick(deadline)).decision is None
    assert only(safety.tick(deadline + 1)).decision is not None
    assert safety.watchdog_deadline_ns is None  # held: nothing left to expire


def test_sensor_time_watchdog_holds_when_features_run_ahead(safety: MotorSafety) -> None:
    send(safety, intent_message(1, Intent.OPEN, sensor_time_ns=1_000 * MS), 0)
    assert safety.features(1_000 * MS + TIMEOUT).decision is None
    held = safety.features(1_000 * MS + TIMEOUT + 10 * MS)
    assert held.decision is not None
    assert held.decision.behaviour.hold
    assert held.events[0].details["clock"] == "sensor_time"


def test_intent_stale_by_sensor_time_is_rejected(safety: MotorSafety) -> None:
    safety.features(2_000 * MS)
    outcome = send(safety, intent_message(1, Intent.OPEN, sensor_time_ns=1_800 * MS), 0)
    assert outcome.rejection is not None
    assert outcome.rejection.reason == "stale_intent"
    assert outcome.decision is None
    assert safety.behaviour.hold  # never moved


def test_intent_stale_by_wall_time_is_rejected(safety: MotorSafety) -> None:
    outcome = safety.intent(intent_message(1, Intent.OPEN), received_ns=0, now_ns=TIMEOUT + 1)
    assert outcome.rejection is not None
    assert outcome.rejection.reason == "stale_intent"
    assert "waited" in outcome.rejection.text


def test_a_restarted_sensor_clock_does_not_make_intents_stale(safety: MotorSafety) -> None:
    safety.features(500_000 * MS)
    send(safety, intent_message(1, Intent.OPEN, sensor_time_ns=500_000 * MS), 0)
    safety.features(10 * MS)  # the gateway restarted: sensor time starts again
    outcome = send(safety, intent_message(2, Intent.CLOSE, sensor_time_ns=10 * MS), 10 * MS)
    assert outcome.rejection is None


def test_a_backlog_after_a_stall_is_stale_until_it_catches_up(safety: MotorSafety) -> None:
    # Ticks arrive 2 ms after they were sensed; then the source stalls 2 s and floods its
    # backlog: every tick is fresh by sensor time (features and intents alike), but the
    # patient moved on 2 s ago.
    for seq in range(1, 11):
        safety.features(seq * 10 * MS, received_ns=seq * 10 * MS + 2 * MS)
        send(safety, intent_message(seq, Intent.OPEN), seq * 10 * MS + 3 * MS)
    assert only(safety.tick(103 * MS + TIMEOUT + 1)).decision is not None  # held
    for seq in range(11, 211):  # sensed 0.11-2.1 s; all arrive within 0.2 s from 2.1 s
        arrival = 2_100 * MS + seq * MS
        safety.features(seq * 10 * MS, received_ns=arrival)
        outcome = send(safety, intent_message(seq, Intent.CLOSE), arrival)
        assert outcome.rejection is not None, seq
        assert "ms ago by the host's clock" in outcome.rejection.text
    assert safety.behaviour.hold  # the backlog never moved the motor
    # Caught up: a tick sensed 2.4 s, here 2 ms later, is fresh.
    safety.features(2_400 * MS, received_ns=2_402 * MS)
    caught_up = send(safety, intent_message(240, Intent.CLOSE), 2_403 * MS)
    assert caught_up.rejection is None
    assert caught_up.decision is not None
    assert caught_up.decision.behaviour == Behaviour(EXTEND, "classifier", hold=False)


def test_a_starved_bridge_refuses_the_intents_it_reads_late(safety: MotorSafety) -> None:
    # Stamped on arrival when the bridge runs again, 300 ms late: on time by its stamp and by
    # sensor time, but sensed 300 ms ago.
    safety.features(10 * MS, received_ns=12 * MS)
    send(safety, intent_message(1, Intent.OPEN), 13 * MS)
    safety.features(20 * MS, received_ns=320 * MS)
    late = safety.intent(intent_message(2, Intent.CLOSE), received_ns=320 * MS, now_ns=321 * MS)
    assert late.rejection is not None
    assert late.decision is None


def test_a_replay_faster_than_real_time_is_never_stale(safety: MotorSafety) -> None:
    for seq in range(1, 200):  # 10 ms of sensor time per 1 ms of wall time
        safety.features(seq * 10 * MS, received_ns=seq * MS)
        outcome = send(safety, intent_message(seq, Intent.OPEN), seq * MS)
        assert outcome.rejection is None


def test_stale_intents_do_not_feed_the_watchdog(safety: MotorSafety) -> None:
    send(safety, intent_message(1, Intent.OPEN), 0)
    stale = safety.intent(intent_message(2, Intent.OPEN), received_ns=0, now_ns=TIMEOUT + 1)
    assert stale.rejection is not None
    assert only(safety.tick(TIMEOUT + 1)).decision is not None  # still expires


def test_unknown_model_version_never_moves_the_motor(safety: MotorSafety) -> None:
    outcome = send(safety, intent_message(1, Intent.OPEN, model_version=7), 0)
    assert outcome.rejection is not None
    assert outcome.rejection.reason == "unknown_model_version"
    assert "7" in outcome.rejection.text
    assert outcome.decision is None
    assert safety.behaviour == Behaviour(EXTEND, "watchdog", hold=True)


def test_no_model_version_means_nothing_is_accepted() -> None:
    safety = MotorSafety()
    outcome = send(safety, intent_message(1, Intent.OPEN, model_version=0), 0)
    assert outcome.rejection is not None
    assert "none yet" in outcome.rejection.text
    assert kinds(only(safety.model(0, now_ns=0))) == ["model_accepted"]
    assert send(safety, intent_message(2, Intent.OPEN, model_version=0), 0).rejection is None


def test_the_two_most_recent_model_versions_are_accepted(safety: MotorSafety) -> None:
    assert safety.accepted_model_versions == {1}
    outcome = only(safety.model(2, now_ns=0))
    assert kinds(outcome) == ["model_accepted"]
    assert outcome.events[0].details["accepted_model_versions"] == [1, 2]
    assert safety.model(2, now_ns=0) == ()  # a repeated announcement changes nothing
    assert send(safety, intent_message(1, Intent.OPEN, model_version=2), 0).rejection is None
    assert send(safety, intent_message(2, Intent.OPEN, model_version=1), 0).rejection is None
    safety.model(3, now_ns=0)
    assert safety.accepted_model_versions == {2, 3}
    retired = send(safety, intent_message(3, Intent.OPEN, model_version=1), 0)
    assert retired.rejection is not None
    assert retired.rejection.reason == "unknown_model_version"


def decisions(outcomes: tuple[Outcome, ...]) -> list[tuple[int, MotorCommand]]:
    return [(o.decision.seq, o.decision.behaviour.command) for o in outcomes if o.decision]


def rejections(outcomes: tuple[Outcome, ...]) -> list[str]:
    return [o.rejection.reason for o in outcomes if o.rejection is not None]


def test_an_intent_of_the_next_version_waits_for_its_announcement(safety: MotorSafety) -> None:
    send(safety, intent_message(1, Intent.OPEN), 0)
    held = send(safety, intent_message(2, Intent.CLOSE, model_version=2), 10 * MS)
    assert held.held
    assert (held.decision, held.rejection) == (None, None)
    assert kinds(held) == ["intents_held"]
    assert held.events[0].details == {"seq": 2, "model_version": 2}
    behind = send(safety, intent_message(3, Intent.RELAX, model_version=2), 20 * MS)
    assert behind.held
    assert behind.events == ()  # one event per episode, not per intent
    assert safety.held_intents == 2
    assert safety.behaviour == Behaviour(RETRACT, "classifier", hold=False)  # nothing changed
    outcomes = safety.model(2, now_ns=30 * MS)
    assert kinds(outcomes[0]) == ["model_accepted"]
    assert outcomes[0].events[0].details["released_intents"] == 2
    # In arrival order, each with its own command, as if they had just arrived.
    assert decisions(outcomes) == [(2, EXTEND), (3, EXTEND)]
    assert [o.decision.model_version for o in outcomes if o.decision] == [2, 2]
    assert safety.held_intents == 0
    assert send(safety, intent_message(4, Intent.OPEN, model_version=2), 40 * MS).decision


def test_held_intents_are_rejected_when_the_announcement_does_not_come(
    safety: MotorSafety,
) -> None:
    send(safety, intent_message(1, Intent.OPEN), 0)
    assert send(safety, intent_message(2, Intent.CLOSE, model_version=2), 10 * MS).held
    # Meanwhile the wall-time watchdog runs on the last accepted intent: it holds the motor.
    at_deadline = safety.tick(10 * MS + TIMEOUT)
    assert [kinds(o) for o in at_deadline] == [["watchdog_hold"]]
    assert safety.held_intents == 1  # exactly the timeout: still waiting
    expired = safety.tick(10 * MS + TIMEOUT + 1)
    assert rejections(expired) == ["unknown_model_version"]
    rejection = expired[0].rejection
    assert rejection is not None
    assert "not announced within 100 ms" in rejection.text
    assert rejection.sensor_time_ns == 20 * MS
    assert decisions(expired) == []
    assert safety.behaviour == Behaviour(RETRACT, "watchdog", hold=True)  # CLOSE never applied
    late = safety.model(2, now_ns=200 * MS)
    assert late[0].events[0].details["released_intents"] == 0
    assert len(late) == 1


def test_intents_behind_a_held_one_keep_their_order(safety: MotorSafety) -> None:
    send(safety, intent_message(1, Intent.CLOSE), 0)
    assert send(safety, intent_message(2, Intent.OPEN, model_version=2), 10 * MS).held
    assert send(safety, intent_message(3, Intent.RELAX), 20 * MS).held  # v1, but behind
    outcomes = safety.tick(10 * MS + TIMEOUT + 1)
    assert rejections(outcomes) == ["unknown_model_version"]
    assert decisions(outcomes) == [(3, EXTEND)]  # relax repeats CLOSE's "extend": OPEN never ran
    assert safety.held_intents == 0


def test_only_the_next_version_is_held(safety: MotorSafety) -> None:
    for version in (0, 3, 7):
        outcome = send(safety, intent_message(version + 1, Intent.OPEN, model_version=version), 0)
        assert outcome.rejection is not None, version
        assert outcome.rejection.reason == "unknown_model_version"
        assert not outcome.held
    assert safety.held_intents == 0


def test_a_held_intent_is_rejected_at_once_when_stale(safety: MotorSafety) -> None:
    safety.features(1_000 * MS)
    late = safety.intent(
        intent_message(1, Intent.OPEN, sensor_time_ns=1_000 * MS, model_version=2),
        received_ns=0,
        now_ns=TIMEOUT + 1,
    )
    assert late.rejection is not None
    assert late.rejection.reason == "stale_intent"
    assert safety.held_intents == 0


def test_a_released_intent_is_checked_again(safety: MotorSafety) -> None:
    safety.features(20 * MS)
    assert send(safety, intent_message(2, Intent.OPEN, model_version=2), 0).held
    safety.features(20 * MS + TIMEOUT + 10 * MS)  # features ran ahead while it waited
    outcomes = safety.model(2, now_ns=10 * MS)
    assert rejections(outcomes) == ["stale_intent"]
    assert decisions(outcomes) == []


def test_a_reported_version_is_taken_only_if_newer(safety: MotorSafety) -> None:
    safety.model(3, now_ns=0)
    assert safety.model_reported(2, now_ns=0) == ()  # a lagging service's reply
    assert safety.model_reported(3, now_ns=0) == ()
    assert safety.accepted_model_versions == {1, 3}
    assert send(safety, intent_message(1, Intent.OPEN, model_version=4), 0).held
    outcomes = safety.model_reported(4, now_ns=10 * MS)
    assert kinds(outcomes[0]) == ["model_accepted"]
    assert decisions(outcomes) == [(1, RETRACT)]
    assert safety.accepted_model_versions == {3, 4}
    assert MotorSafety().model_reported(5, now_ns=0) != ()  # nothing known yet: taken


def test_the_number_of_held_intents_is_bounded(safety: MotorSafety) -> None:
    for seq in range(MAX_HELD_INTENTS):
        assert send(safety, intent_message(seq, Intent.OPEN, model_version=2), 0).held
    full = send(safety, intent_message(MAX_HELD_INTENTS, Intent.OPEN, model_version=2), 0)
    assert full.rejection is not None
    assert full.rejection.reason == "too_many_held_intents"
    assert len(safety.model(2, now_ns=0)) == 1 + MAX_HELD_INTENTS


def test_override_wins_over_the_classifier(safety: MotorSafety) -> None:
    send(safety, intent_message(1, Intent.CLOSE), 0)
    pressed = safety.override(override_message(1, pressed=True), "button")
    assert pressed.decision is not None
    assert pressed.decision.behaviour == Behaviour(RETRACT, "override", hold=False)
    assert kinds(pressed) == ["override_pressed"]
    assert safety.override_pressed
    during = send(safety, intent_message(2, Intent.CLOSE), 10 * MS)
    assert during.decision is not None
    assert during.decision.behaviour == Behaviour(RETRACT, "override", hold=False)
    assert during.decision.seq == 2  # still one command per intent


def test_override_wins_over_the_watchdog(safety: MotorSafety) -> None:
    send(safety, intent_message(1, Intent.CLOSE), 0)
    safety.override(override_message(1, pressed=True), "button")
    assert safety.tick(10 * TIMEOUT) == ()
    assert safety.behaviour == Behaviour(RETRACT, "override", hold=False)


def test_release_extends_then_the_classifier_resumes_from_extend(safety: MotorSafety) -> None:
    send(safety, intent_message(1, Intent.OPEN), 0)  # classifier: retract
    safety.override(override_message(1, pressed=True), "button")
    released = safety.override(override_message(2, pressed=False), "button")
    assert released.decision is not None
    assert released.decision.behaviour == Behaviour(EXTEND, "override", hold=False)
    assert kinds(released) == ["override_released"]
    # Released and no intents: keep extending, the watchdog does not hold a human command.
    assert only(safety.tick(10 * TIMEOUT)).decision is None
    resumed = send(safety, intent_message(200, Intent.RELAX), 20 * TIMEOUT)
    assert resumed.decision is not None
    # Relax repeats the last command, which is now the release's "extend", not "retract".
    assert resumed.decision.behaviour == Behaviour(EXTEND, "classifier", hold=False)
    assert "override_cleared" in kinds(resumed)


def test_repeated_override_states_change_nothing(safety: MotorSafety) -> None:
    # Nothing pressed: releasing changes nothing.
    assert safety.override(override_message(1, pressed=False), "button") == Outcome()
    safety.override(override_message(2, pressed=True), "button")
    assert safety.override(override_message(3, pressed=True), "button") == Outcome()


def test_an_origin_repeating_its_state_changes_nothing_while_another_presses(
    safety: MotorSafety,
) -> None:
    send(safety, intent_message(1, Intent.CLOSE), 0)
    safety.override(override_message(1, pressed=True), "button")
    assert safety.override(override_message(1, pressed=False), "therapist") == Outcome()
    safety.override(override_message(2, pressed=True), "therapist")
    assert safety.override(override_message(3, pressed=True), "therapist") == Outcome()
    assert safety.override(override_message(2, pressed=True), "button") == Outcome()
    assert safety.override_pressed_by == ("button", "therapist")


@pytest.mark.parametrize("first", ["button", "therapist"])
def test_pressed_by_both_stays_pressed_until_the_last_releases(
    safety: MotorSafety, first: OverrideOrigin
) -> None:
    second: OverrideOrigin = "therapist" if first == "button" else "button"
    send(safety, intent_message(1, Intent.CLOSE), 0)  # classifier: extend
    pressed = safety.override(override_message(1, pressed=True), first)
    assert pressed.decision is not None
    assert pressed.decision.behaviour == Behaviour(RETRACT, "override", hold=False)
    assert [(e.kind, e.details) for e in pressed.events] == [
        ("override_pressed", {"origin": first, "pressed_by": [first]})
    ]

    also = safety.override(override_message(1, pressed=True), second)
    assert also.decision is None  # already retracting: nothing new for the motor
    assert kinds(also) == ["override_also_pressed"]
    assert also.events[0].details["origin"] == second

    # One lets go, the other still holds: the hand stays open, through intents too.
    one_released = safety.override(override_message(2, pressed=False), first)
    assert one_released.decision is None
    assert kinds(one_released) == ["override_still_pressed"]
    assert one_released.events[0].details == {"origin": first, "pressed_by": [second]}
    assert safety.override_pressed_by == (second,)
    during = send(safety, intent_message(2, Intent.CLOSE), 10 * MS)
    assert during.decision is not None
    assert during.decision.behaviour == Behaviour(RETRACT, "override", hold=False)
    assert kinds(during) == []  # not cleared: the override is still pressed

    last_released = safety.override(override_message(2, pressed=False), second)
    assert last_released.decision is not None
    assert last_released.decision.behaviour == Behaviour(EXTEND, "override", hold=False)
    assert [(e.kind, e.details) for e in last_released.events] == [
        ("override_released", {"origin": second, "pressed_by": []})
    ]
    assert not safety.override_pressed
    resumed = send(safety, intent_message(3, Intent.OPEN), 20 * MS)
    assert resumed.decision is not None
    assert resumed.decision.behaviour == Behaviour(RETRACT, "classifier", hold=False)
    assert "override_cleared" in kinds(resumed)


def test_a_press_after_the_release_presses_again_before_any_intent(safety: MotorSafety) -> None:
    send(safety, intent_message(1, Intent.CLOSE), 0)
    safety.override(override_message(1, pressed=True), "therapist")
    safety.override(override_message(2, pressed=False), "therapist")  # extending, "released"
    again = safety.override(override_message(1, pressed=True), "button")
    assert again.decision is not None
    assert again.decision.behaviour == Behaviour(RETRACT, "override", hold=False)
    assert kinds(again) == ["override_pressed"]


def test_an_unknown_origin_is_refused(safety: MotorSafety) -> None:
    with pytest.raises(ValueError, match="origin 'pedal'"):
        safety.override(override_message(1, pressed=True), "pedal")  # type: ignore[arg-type]
    assert not safety.override_pressed


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(OVERRIDE_ORIGINS), st.booleans()), max_size=30))
def test_the_override_is_pressed_exactly_while_some_origin_presses(
    presses: list[tuple[OverrideOrigin, bool]],
) -> None:
    safety = MotorSafety(SafetySettings(watchdog_timeout_s=0.1), model_version=1)
    send(safety, intent_message(1, Intent.CLOSE), 0)
    state = dict.fromkeys(OVERRIDE_ORIGINS, False)
    ever_pressed = False
    for seq, (origin, pressed) in enumerate(presses, start=1):
        outcome = safety.override(override_message(seq, pressed=pressed), origin)
        was_pressed = any(state.values())
        changed = state[origin] != pressed
        state[origin] = pressed
        assert safety.override_pressed == any(state.values())
        assert safety.override_pressed_by == tuple(o for o in OVERRIDE_ORIGINS if state[o])
        # One event per change of an origin, none for a repeat; the motor is told something
        # only when the override as a whole is pressed or released.
        assert len(outcome.events) == int(changed)
        assert (outcome.decision is not None) == (was_pressed != any(state.values()))
        ever_pressed = ever_pressed or any(state.values())
        if any(state.values()):
            assert safety.behaviour == Behaviour(RETRACT, "override", hold=False)
        elif ever_pressed:  # released: extend until the next fresh intent
            assert safety.behaviour == Behaviour(EXTEND, "override", hold=False)
        else:
            assert safety.behaviour == Behaviour(EXTEND, "classifier", hold=False)


def test_motion_limit_fault_holds_even_against_the_override(safety: MotorSafety) -> None:
    send(safety, intent_message(1, Intent.OPEN), 0)
    fault = safety.reading(MotorReading(position_counts=9_000.0, velocity_counts_per_s=0.0))
    assert fault.decision is not None
    assert fault.decision.behaviour.hold
    assert kinds(fault) == ["motion_limit"]
    assert fault.events[0].severity == "error"
    assert safety.override(override_message(1, pressed=True), "button").decision is None
    during = send(safety, intent_message(2, Intent.OPEN), 10 * MS)
    assert during.decision is not None
    assert during.decision.behaviour.hold
    cleared = safety.reading(MotorReading(position_counts=100.0, velocity_counts_per_s=0.0))
    assert kinds(cleared) == ["motion_limit_cleared"]
    assert cleared.decision is not None
    assert cleared.decision.behaviour == Behaviour(RETRACT, "override", hold=False)


def test_speed_limit_violation_is_a_fault() -> None:
    limits = MotionLimits(max_speed_counts_per_s=1_000.0)
    assert limits.violation(MotorReading(0.0, 999.0)) is None
    violation = limits.violation(MotorReading(0.0, -1_001.0))
    assert violation is not None
    assert "speed" in violation


def test_rejects_a_non_positive_timeout() -> None:
    with pytest.raises(ValueError, match="positive"):
        SafetySettings(watchdog_timeout_s=0.0)


def test_a_bridge_that_needs_a_feature_refuses_an_intent_before_the_first_one() -> None:
    # A restarted bridge whose first intent came before any feature tick: sensed long ago,
    # but with nothing to tell its age by, it looked fresh.
    settings = SafetySettings(watchdog_timeout_s=0.1, intent_needs_a_feature=True)
    safety = MotorSafety(settings, model_version=1)
    first = send(safety, intent_message(1, Intent.OPEN, sensor_time_ns=10 * MS), 600 * MS)
    assert first.rejection is not None
    assert "before the device's first feature tick" in first.rejection.text
    assert first.decision is None
    safety.features(580 * MS, received_ns=582 * MS)
    stale = send(safety, intent_message(2, Intent.OPEN, sensor_time_ns=20 * MS), 601 * MS)
    assert stale.rejection is not None
    assert "by the host's clock" in stale.rejection.text
    fresh = send(safety, intent_message(3, Intent.OPEN, sensor_time_ns=580 * MS), 603 * MS)
    assert fresh.rejection is None
    assert fresh.decision is not None


def test_without_the_setting_an_intent_before_any_feature_is_taken() -> None:
    # A simulated motor, a replay's or a test's bridge that is sent intents alone.
    safety = MotorSafety(SafetySettings(watchdog_timeout_s=0.1), model_version=1)
    taken = send(safety, intent_message(1, Intent.OPEN, sensor_time_ns=10 * MS), 600 * MS)
    assert taken.rejection is None
    assert taken.decision is not None
