"""The motor bridge's safety logic while a calibration drives the motor: the protocol's
command instead of the classifier's, its own watchdog and lapse, the override and motion
faults still winning, and a hold (no motion) when it ends."""

from __future__ import annotations

import pytest

from orthosis.intents import Intent, MotorCommand
from orthosis.wire.messages import CalibrationMotorCommand, Override
from orthosis_services.motor_bridge.behaviour import Behaviour, Outcome
from orthosis_services.motor_bridge.motion_limits import SafetySettings
from orthosis_services.motor_bridge.motor_driver import MotorReading
from orthosis_services.motor_bridge.safety import MotorSafety
from tests.message_builders import intent_message

MS = 1_000_000
RETRACT, EXTEND = MotorCommand.RETRACT_TENDON, MotorCommand.EXTEND_TENDON


def command(
    seq: int, motor: MotorCommand, *, active: bool = True, calibration_id: str = "c1"
) -> CalibrationMotorCommand:
    return CalibrationMotorCommand(
        device="d1", calibration_id=calibration_id, seq=seq, active=active, command=motor,
        wall_time_ns=0,
    )  # fmt: skip


def kinds(outcomes: tuple[Outcome, ...] | Outcome) -> list[str]:
    items = (outcomes,) if isinstance(outcomes, Outcome) else outcomes
    return [event.kind for outcome in items for event in outcome.events]


@pytest.fixture
def safety() -> MotorSafety:
    return MotorSafety(
        SafetySettings(watchdog_timeout_s=0.1, calibration_lapse_s=1.0), model_version=1
    )


def test_the_protocol_drives_the_motor_and_intents_do_not(safety: MotorSafety) -> None:
    started = safety.calibration(command(0, RETRACT), received_ns=0)
    assert started.decision is not None
    assert started.decision.behaviour == Behaviour(RETRACT, "calibration", hold=False)
    assert kinds(started) == ["calibration_started"]
    assert safety.calibrating
    during = safety.intent(intent_message(1, Intent.CLOSE), received_ns=10 * MS, now_ns=10 * MS)
    assert during.rejection is None
    assert during.decision is not None
    assert during.decision.behaviour == Behaviour(RETRACT, "calibration", hold=False)


def test_a_silent_calibration_is_held_then_lapses(safety: MotorSafety) -> None:
    safety.calibration(command(0, RETRACT), received_ns=0)
    assert safety.tick(50 * MS) == ()
    held = safety.tick(150 * MS)
    assert kinds(held) == ["watchdog_hold"]
    assert safety.behaviour == Behaviour(RETRACT, "watchdog", hold=True)
    # Intents do not take over while the calibration may still come back.
    safety.intent(intent_message(1, Intent.CLOSE), received_ns=200 * MS, now_ns=200 * MS)
    assert safety.behaviour.hold
    resumed = safety.calibration(command(1, EXTEND), received_ns=300 * MS)
    assert resumed.decision is not None
    assert resumed.decision.behaviour == Behaviour(EXTEND, "calibration", hold=False)
    assert "calibration_lapsed" in kinds(safety.tick(1_500 * MS))
    assert not safety.calibrating
    assert safety.behaviour == Behaviour(EXTEND, "watchdog", hold=True)


def test_the_end_holds_until_a_fresh_intent_resumes_from_the_last_command(
    safety: MotorSafety,
) -> None:
    safety.calibration(command(0, RETRACT), received_ns=0)
    assert safety.calibration(command(1, RETRACT, calibration_id="other", active=False),
                              received_ns=0) == Outcome()  # fmt: skip
    ended = safety.calibration(command(2, RETRACT, active=False), received_ns=10 * MS)
    assert kinds(ended) == ["calibration_ended"]
    assert ended.decision is not None
    assert ended.decision.behaviour == Behaviour(RETRACT, "watchdog", hold=True)
    relax = safety.intent(intent_message(1, Intent.RELAX), received_ns=20 * MS, now_ns=20 * MS)
    assert relax.decision is not None
    assert relax.decision.behaviour == Behaviour(RETRACT, "classifier", hold=False)


def test_the_override_wins_over_the_calibration(safety: MotorSafety) -> None:
    safety.calibration(command(0, EXTEND), received_ns=0)
    pressed = safety.override(Override(device="d1", seq=0, pressed=True, wall_time_ns=0), "button")
    assert pressed.decision is not None
    assert pressed.decision.behaviour == Behaviour(RETRACT, "override", hold=False)
    during = safety.calibration(command(1, EXTEND), received_ns=10 * MS)
    assert during.decision is None  # nothing changes for the motor
    assert safety.behaviour == Behaviour(RETRACT, "override", hold=False)
    safety.override(Override(device="d1", seq=1, pressed=False, wall_time_ns=0), "button")
    assert safety.behaviour == Behaviour(EXTEND, "override", hold=False)
    back = safety.calibration(command(2, RETRACT), received_ns=20 * MS)
    assert "override_cleared" in kinds(back)
    assert safety.behaviour == Behaviour(RETRACT, "calibration", hold=False)


def test_a_motion_fault_holds_against_the_calibration(safety: MotorSafety) -> None:
    safety.calibration(command(0, RETRACT), received_ns=0)
    fault = safety.reading(MotorReading(position_counts=9_000.0, velocity_counts_per_s=0.0))
    assert fault.decision is not None
    assert fault.decision.behaviour.hold
    assert safety.calibration(command(1, RETRACT), received_ns=10 * MS).decision is None
    assert safety.behaviour.hold


def test_the_lapse_is_never_shorter_than_the_watchdog_timeout() -> None:
    safety = MotorSafety(
        SafetySettings(watchdog_timeout_s=0.5, calibration_lapse_s=0.1), model_version=1
    )
    safety.calibration(command(0, RETRACT), received_ns=0)
    assert safety.tick(300 * MS) == ()  # neither held nor lapsed within the watchdog timeout
    assert kinds(safety.tick(600 * MS)) == ["calibration_lapsed"]
    with pytest.raises(ValueError, match="calibration_lapse_s"):
        SafetySettings(calibration_lapse_s=0.0)
