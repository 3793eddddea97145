"""The simulated tendon motor: plausible travel, limits, holding, and step-size independence."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from orthosis.intents import MotorCommand
from orthosis_services.motor_bridge.motor_driver import (
    MotorDriver,
    SimulatedMotor,
    TendonDynamics,
)

MS = 1_000_000


def run_until(
    motor: SimulatedMotor, end_ns: int, step_ns: int = 10 * MS, start_ns: int = 0
) -> None:
    for now in range(start_ns + step_ns, end_ns + 1, step_ns):
        motor.update(now)


def test_is_a_motor_driver() -> None:
    driver: MotorDriver = SimulatedMotor()
    assert driver.read().position_counts == TendonDynamics().extended_position_counts


def test_full_stroke_takes_about_a_second() -> None:
    dynamics = TendonDynamics()
    motor = SimulatedMotor(dynamics)
    motor.command(MotorCommand.RETRACT_TENDON)
    stroke = dynamics.retracted_position_counts - dynamics.extended_position_counts
    times = []
    for now in range(10 * MS, 3_000 * MS, 10 * MS):
        motor.update(now)
        if motor.read().position_counts >= dynamics.extended_position_counts + 0.95 * stroke:
            times.append(now)
            break
    assert times, "never reached 95 % of the stroke"
    assert 0.7e9 <= times[0] <= 1.5e9


def test_speed_limit_and_no_overshoot() -> None:
    dynamics = TendonDynamics()
    motor = SimulatedMotor(dynamics)
    motor.command(MotorCommand.RETRACT_TENDON)
    previous = motor.read().position_counts
    for now in range(MS, 3_000 * MS, MS):
        motor.update(now)
        reading = motor.read()
        assert abs(reading.velocity_counts_per_s) <= dynamics.max_speed_counts_per_s + 1e-9
        assert reading.position_counts - previous <= dynamics.max_speed_counts_per_s * 1e-3 + 1e-9
        assert reading.position_counts <= dynamics.retracted_position_counts + 1e-9
        previous = reading.position_counts
    assert reading.position_counts == pytest.approx(dynamics.retracted_position_counts, abs=1.0)


def test_extend_returns_to_the_extended_position() -> None:
    dynamics = TendonDynamics()
    motor = SimulatedMotor(dynamics, position_counts=dynamics.retracted_position_counts)
    motor.command(MotorCommand.EXTEND_TENDON)
    run_until(motor, 3_000 * MS)
    assert motor.read().position_counts == pytest.approx(dynamics.extended_position_counts, abs=1.0)


def test_hold_stops_in_place() -> None:
    motor = SimulatedMotor()
    motor.command(MotorCommand.RETRACT_TENDON)
    run_until(motor, 300 * MS)
    motor.hold()
    held = motor.read()
    assert held.velocity_counts_per_s == 0.0
    assert 0 < held.position_counts < TendonDynamics().retracted_position_counts
    run_until(motor, 2_000 * MS, start_ns=300 * MS)
    assert motor.read() == held


def test_targets_and_start_are_clamped_to_the_position_limits() -> None:
    dynamics = TendonDynamics(retracted_position_counts=9_000.0, max_position_counts=5_450.0)
    assert dynamics.target_of(MotorCommand.RETRACT_TENDON) == 5_450.0
    motor = SimulatedMotor(dynamics, position_counts=-5_000.0)
    assert motor.read().position_counts == dynamics.min_position_counts
    motor.command(MotorCommand.RETRACT_TENDON)
    run_until(motor, 5_000 * MS)
    assert motor.read().position_counts <= dynamics.max_position_counts


def test_time_must_not_go_backwards() -> None:
    motor = SimulatedMotor(start_ns=100)
    with pytest.raises(ValueError, match="backwards"):
        motor.update(99)


def test_rejects_inconsistent_dynamics() -> None:
    with pytest.raises(ValueError, match="exceeds"):
        TendonDynamics(min_position_counts=10.0, max_position_counts=0.0)
    with pytest.raises(ValueError, match="positive"):
        TendonDynamics(time_constant_s=0.0)


@settings(max_examples=100, deadline=None)
@given(
    steps=st.lists(st.integers(1, 400 * MS), min_size=1, max_size=30),
    start=st.floats(-110.0, 5_450.0),
    command=st.sampled_from(list(MotorCommand)),
)
def test_position_does_not_depend_on_step_size(
    steps: list[int], start: float, command: MotorCommand
) -> None:
    fine = SimulatedMotor(position_counts=start)
    coarse = SimulatedMotor(position_counts=start)
    fine.command(command)
    coarse.command(command)
    now = 0
    for step in steps:
        now += step
        fine.update(now)
    coarse.update(now)
    assert fine.read().position_counts == pytest.approx(coarse.read().position_counts, abs=1e-6)
    assert fine.read().velocity_counts_per_s == pytest.approx(
        coarse.read().velocity_counts_per_s, abs=1e-6
    )
