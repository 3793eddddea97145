"""The motor bridge's safety logic, without Zenoh: watchdog by wall and sensor time, the
override, model-version acceptance and motion limits."""

from __future__ import annotations

import pytest

from orthosis.intents import Intent, MotorCommand
from orthosis.messages import IntentMessage, Override
from orthosis_services.motor_bridge.motor_driver import MotorReading
from orthosis_services.motor_bridge.safety import (
    Behaviour,
    MotionLimits,
    MotorSafety,
    Outcome,
    SafetySettings,
)

MS = 1_000_000
TIMEOUT = 100 * MS
RETRACT, EXTEND = MotorCommand.RETRACT_TENDON, MotorCommand.EXTEND_TENDON


def intent_message(
    seq: int, intent: Intent, *, sensor_time_ns: int | None = None, model_version: int = 1
) -> IntentMessage:
    return IntentMessage(
        device="d1",
        seq=seq,
        sensor_time_ns=seq * 10 * MS if sensor_time_ns is None else sensor_time_ns,
        intent=intent,
        ensemble_probabilities=[0.2, 0.4, 0.4],
        model_version=model_version,
        config_version=0,
    )


def override_message(seq: int, *, pressed: bool) -> Override:
    return Override(device="d1", seq=seq, pressed=pressed, wall_time_ns=0)


def send(safety: MotorSafety, message: IntentMessage, now_ns: int) -> Outcome:
    return safety.intent(message, received_ns=now_ns, now_ns=now_ns)


def kinds(outcome: Outcome) -> list[str]:
    return [event.kind for event in outcome.events]


@pytest.fixture
def safety() -> MotorSafety:
    return MotorSafety(SafetySettings(watchdog_timeout_s=0.1), model_version=1)


def test_held_until_the_first_intent(safety: MotorSafety) -> None:
    assert safety.behaviour == Behaviour(EXTEND, "watchdog", hold=True)
    assert safety.tick(10_000 * MS).decision is None  # nothing to expire yet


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
    assert safety.tick(TIMEOUT).decision is None  # exactly the timeout: still fine
    held = safety.tick(TIMEOUT + 1)
    assert held.decision is not None
    assert held.decision.behaviour == Behaviour(RETRACT, "watchdog", hold=True)
    assert held.decision.seq == 1  # refers to the last intent seen
    assert kinds(held) == ["watchdog_hold"]
    assert held.events[0].details["clock"] == "wall_time"
    assert safety.tick(TIMEOUT + 50 * MS).decision is None  # one hold, not one per tick
    # The classifier resumes from its previous command: relax repeats "retract".
    resumed = send(safety, intent_message(2, Intent.RELAX), 500 * MS)
    assert resumed.decision is not None
    assert resumed.decision.behaviour == Behaviour(RETRACT, "classifier", hold=False)
    assert kinds(resumed) == ["watchdog_release"]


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


def test_stale_intents_do_not_feed_the_watchdog(safety: MotorSafety) -> None:
    send(safety, intent_message(1, Intent.OPEN), 0)
    stale = safety.intent(intent_message(2, Intent.OPEN), received_ns=0, now_ns=TIMEOUT + 1)
    assert stale.rejection is not None
    assert safety.tick(TIMEOUT + 1).decision is not None  # still expires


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
    assert kinds(safety.model(0)) == ["model_accepted"]
    assert send(safety, intent_message(2, Intent.OPEN, model_version=0), 0).rejection is None


def test_the_two_most_recent_model_versions_are_accepted(safety: MotorSafety) -> None:
    assert safety.accepted_model_versions == {1}
    outcome = safety.model(2)
    assert kinds(outcome) == ["model_accepted"]
    assert outcome.events[0].details["accepted_model_versions"] == [1, 2]
    assert safety.model(2).events == ()  # a repeated announcement changes nothing
    assert send(safety, intent_message(1, Intent.OPEN, model_version=2), 0).rejection is None
    assert send(safety, intent_message(2, Intent.OPEN, model_version=1), 0).rejection is None
    safety.model(3)
    assert safety.accepted_model_versions == {2, 3}
    retired = send(safety, intent_message(3, Intent.OPEN, model_version=1), 0)
    assert retired.rejection is not None
    assert retired.rejection.reason == "unknown_model_version"


def test_override_wins_over_the_classifier(safety: MotorSafety) -> None:
    send(safety, intent_message(1, Intent.CLOSE), 0)
    pressed = safety.override(override_message(1, pressed=True))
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
    safety.override(override_message(1, pressed=True))
    assert safety.tick(10 * TIMEOUT) == Outcome()
    assert safety.behaviour == Behaviour(RETRACT, "override", hold=False)


def test_release_extends_then_the_classifier_resumes_from_extend(safety: MotorSafety) -> None:
    send(safety, intent_message(1, Intent.OPEN), 0)  # classifier: retract
    safety.override(override_message(1, pressed=True))
    released = safety.override(override_message(2, pressed=False))
    assert released.decision is not None
    assert released.decision.behaviour == Behaviour(EXTEND, "override", hold=False)
    assert kinds(released) == ["override_released"]
    # Released and no intents: keep extending, the watchdog does not hold a human command.
    assert safety.tick(10 * TIMEOUT).decision is None
    resumed = send(safety, intent_message(2, Intent.RELAX), 20 * TIMEOUT)
    assert resumed.decision is not None
    # Relax repeats the last command, which is now the release's "extend", not "retract".
    assert resumed.decision.behaviour == Behaviour(EXTEND, "classifier", hold=False)
    assert "override_cleared" in kinds(resumed)


def test_repeated_override_states_change_nothing(safety: MotorSafety) -> None:
    assert safety.override(override_message(1, pressed=False)) == Outcome()  # nothing pressed
    safety.override(override_message(2, pressed=True))
    assert safety.override(override_message(3, pressed=True)) == Outcome()


def test_motion_limit_fault_holds_even_against_the_override(safety: MotorSafety) -> None:
    send(safety, intent_message(1, Intent.OPEN), 0)
    fault = safety.reading(MotorReading(position_counts=9_000.0, velocity_counts_per_s=0.0))
    assert fault.decision is not None
    assert fault.decision.behaviour.hold
    assert kinds(fault) == ["motion_limit"]
    assert fault.events[0].severity == "error"
    assert safety.override(override_message(1, pressed=True)).decision is None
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
