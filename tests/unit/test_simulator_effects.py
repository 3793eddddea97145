"""Each simulator effect is measurably present when it alone is on and absent when every
effect is off: one signature statistic per effect, computed on the streams, with the
subject's own parameters where the statistic needs the true patterns. Switching effects
never changes the random draws."""

from __future__ import annotations

import numpy as np
import pytest

from orthosis.array_types import FloatArray
from orthosis.features.feature_stage import EmgKind
from orthosis.intents import Intent
from orthosis.protocols import Condition, ProtocolStep, ScriptedSession
from orthosis.sim.drift_effects import SimulatorEffects, subject_with_effects
from orthosis.sim.simulated_subject import ProtocolScript, SimulatedStreams, SimulatedSubject
from orthosis.sim.subject_physiology import CHANNEL_ANGLES

S = 1_000_000_000
SEEDS = (1, 2, 3)
NONE = SimulatorEffects.none()


def perform(
    seed: int,
    effects: SimulatorEffects,
    script: ProtocolScript = "complete",
    recording: int = 2,
    emg_kind: EmgKind = "envelope",
) -> tuple[SimulatedSubject, ScriptedSession, SimulatedStreams]:
    subject = SimulatedSubject(seed, effects)
    protocol = subject.protocol(script, recording=recording)
    streams = subject.perform(protocol, recording=recording, emg_kind=emg_kind)
    return subject, protocol, streams


def emg_mean(streams: SimulatedStreams, start_ns: float, stop_ns: float) -> FloatArray:
    """Mean EMG frame (8,) over [start, stop)."""
    times, values = np.asarray(streams.emg.times_ns), np.asarray(streams.emg.values)
    chosen = (times >= start_ns) & (times < stop_ns)
    assert chosen.sum() > 10
    mean: FloatArray = values[chosen].mean(axis=0)
    return mean


def steady(streams: SimulatedStreams, step: ProtocolStep) -> FloatArray:
    """EMG once the muscles have reached the instruction (reaction ≤ 0.7 s, τ ≤ 0.15 s)."""
    return emg_mean(streams, step.start_ns + 1.3 * S, step.end_ns - 0.1 * S)


def rises(
    streams: SimulatedStreams,
    protocol: ScriptedSession,
    instruction: Intent,
    condition: Condition | None = None,
) -> list[FloatArray]:
    """Per hold of ``instruction``: its steady EMG minus the relax before it, (8,) each."""
    steps = protocol.steps
    return [
        steady(streams, step) - steady(streams, steps[i - 1])
        for i, step in enumerate(steps)
        if step.instruction == instruction and condition in (None, step.condition)
    ]


def centroid(pattern: FloatArray) -> float:
    """Circular centre of mass of an (8,) pattern, in electrode spacings."""
    angle = 2 * np.pi * CHANNEL_ANGLES / 8
    return float(np.arctan2(pattern @ np.sin(angle), pattern @ np.cos(angle)) * 8 / (2 * np.pi))


def unit(vector: FloatArray) -> FloatArray:
    result: FloatArray = vector / np.linalg.norm(vector)
    return result


def co_activation_ratios(seed: int, effects: SimulatorEffects) -> tuple[float, float]:
    """Flexor per extensor component of the open rise, and the reverse of the close rise,
    fitted on the subject's true extensor and flexor patterns."""
    subject, protocol, streams = perform(seed, effects, "abbreviated", 0)
    emg = subject.parameters.emg
    basis = np.stack(
        [emg.extensors.pattern(CHANNEL_ANGLES), emg.flexors.pattern(CHANNEL_ANGLES)], 1
    )
    opening = np.linalg.lstsq(basis, np.mean(rises(streams, protocol, Intent.OPEN), 0), rcond=None)[
        0
    ]
    closing = np.linalg.lstsq(
        basis, np.mean(rises(streams, protocol, Intent.CLOSE), 0), rcond=None
    )[0]
    return float(opening[1] / opening[0]), float(closing[0] / closing[1])


@pytest.mark.parametrize("seed", SEEDS)
def test_co_activation_adds_the_antagonist_pattern(seed: int) -> None:
    on = co_activation_ratios(seed, SimulatorEffects.only("co_activation"))
    emg = SimulatedSubject(seed).physiology.emg
    assert on[0] == pytest.approx(emg.open_co_activation, abs=0.05)
    assert on[1] == pytest.approx(emg.close_co_activation, abs=0.05)
    off = co_activation_ratios(seed, NONE)
    assert abs(off[0]) < 0.02
    assert abs(off[1]) < 0.02


def pose_changes(seed: int, effects: SimulatorEffects) -> tuple[float, float]:
    """Between condition 1 (arm on table) and 2 (off table): the change of the relax level
    (L2 over channels) and of the close pattern's shape (unit vectors)."""
    _, protocol, streams = perform(seed, effects)
    relax = [
        np.mean(
            [
                steady(streams, s)
                for s in protocol.steps
                if s.condition == c and s.instruction == Intent.RELAX
            ],
            0,
        )
        for c in (Condition.ARM_ON_TABLE_MOTOR_OFF, Condition.ARM_OFF_TABLE_MOTOR_OFF)
    ]
    close = [
        unit(np.mean(rises(streams, protocol, Intent.CLOSE, c), 0))
        for c in (Condition.ARM_ON_TABLE_MOTOR_OFF, Condition.ARM_OFF_TABLE_MOTOR_OFF)
    ]
    return float(np.linalg.norm(relax[1] - relax[0])), float(np.linalg.norm(close[1] - close[0]))


@pytest.mark.parametrize("seed", SEEDS)
def test_lifting_the_arm_shifts_the_emg_suddenly(seed: int) -> None:
    level, shape = pose_changes(seed, SimulatorEffects.only("arm_pose"))
    assert level > 5.0  # the flexor synergy's tone when the arm is held up
    assert shape > 0.1
    level, shape = pose_changes(seed, NONE)
    assert level < 1.0
    assert shape < 0.04


def motor_windows(protocol: ScriptedSession) -> list[tuple[ProtocolStep, float, float]]:
    """Commanded holds with the motor's time: moving 0.05–0.9 s after the command (full
    speed), stopped from 2.0 s after it; the muscles are at their drive in both."""
    return [
        (step, float(step.motor_time_ns), float(step.end_ns))
        for step in protocol.steps
        if step.motor_time_ns is not None
    ]


def motor_signatures(seed: int, effects: SimulatorEffects) -> tuple[float, float, float]:
    """Moving minus stopped: mean EMG over channels; the joint angle's second-difference
    spread, as a ratio; the flexor component of the EMG change while retracting."""
    subject, protocol, streams = perform(seed, effects, "abbreviated", 0)
    joint_times, joint = (
        np.asarray(streams.joint_angle.times_ns),
        np.asarray(streams.joint_angle.values),
    )
    flexors = unit(subject.parameters.emg.flexors.pattern(CHANNEL_ANGLES))
    emg_rise, spread_ratio, reflex = [], [], []
    for step, command, end in motor_windows(protocol):
        moving = emg_mean(streams, command + 0.05 * S, command + 0.9 * S)
        stopped = emg_mean(streams, command + 2.0 * S, end - 0.1 * S)
        emg_rise.append(float(np.mean(moving - stopped)))
        if step.instruction == Intent.OPEN:
            reflex.append(float((moving - stopped) @ flexors))

        def curvature(start: float, stop: float) -> float:
            chosen = joint[(joint_times >= start) & (joint_times < stop)]
            return float(np.std(np.diff(chosen, 2)))

        spread_ratio.append(
            curvature(command + 0.05 * S, command + 0.9 * S)
            / curvature(command + 2.0 * S, end - 0.1 * S)
        )
    return float(np.mean(emg_rise)), float(np.mean(spread_ratio)), float(np.mean(reflex))


@pytest.mark.parametrize("seed", SEEDS)
def test_a_moving_motor_adds_emg_and_imu_artefacts(seed: int) -> None:
    emg_rise, spread_ratio, _ = motor_signatures(seed, SimulatorEffects.only("motor_artefacts"))
    assert emg_rise > 2.0
    assert spread_ratio > 2.0
    emg_rise, spread_ratio, _ = motor_signatures(seed, NONE)
    assert abs(emg_rise) < 0.7
    assert spread_ratio < 1.4


@pytest.mark.parametrize("seed", SEEDS)
def test_retracting_the_tendon_provokes_a_flexor_stretch_reflex(seed: int) -> None:
    _, _, reflex = motor_signatures(seed, SimulatorEffects.only("stretch_reflex"))
    assert reflex > 3.0
    _, _, reflex = motor_signatures(seed, NONE)
    assert abs(reflex) < 1.0


def lag_one_correlation(values: FloatArray) -> float:
    """Mean over channels of the raw samples' lag-one correlation."""
    return float(np.mean([np.corrcoef(values[:-1, c], values[1:, c])[0, 1] for c in range(8)]))


@pytest.mark.parametrize("seed", SEEDS)
def test_fatigue_compresses_the_raw_spectrum_as_the_recording_goes_on(seed: int) -> None:
    for effects, low, high in ((SimulatorEffects.only("fatigue"), 0.12, 0.5), (NONE, -0.03, 0.03)):
        _, protocol, streams = perform(seed, effects, emg_kind="raw")
        times, raw = np.asarray(streams.emg.times_ns), np.asarray(streams.emg.values)
        early = lag_one_correlation(raw[times < 30 * S])
        late = lag_one_correlation(raw[times > protocol.duration_ns - 30 * S])
        assert abs(early) < 0.08  # little effort spent yet
        assert low < late < high


@pytest.mark.parametrize("seed", SEEDS)
def test_fatigue_weakens_the_contractions_late_in_a_recording(seed: int) -> None:
    """Same noise and efforts with and without fatigue: the ratio of their contraction
    rises per hold starts at 1 and falls; the subject's own loss bounds how far."""
    _, protocol, tired = perform(seed, SimulatorEffects.only("fatigue"))
    _, _, fresh = perform(seed, NONE)
    ratios = [
        float(np.sum(a) / np.sum(b))
        for instruction in (Intent.OPEN, Intent.CLOSE)
        for a, b in zip(
            rises(tired, protocol, instruction), rises(fresh, protocol, instruction), strict=True
        )
    ]
    holds = len(ratios) // 2
    first = (ratios[0] + ratios[holds]) / 2
    last = (ratios[holds - 1] + ratios[-1]) / 2
    assert first > 0.93
    assert first - last > 0.08
    loss = SimulatedSubject(seed).physiology.fatigue.amplitude_loss
    assert last > 1.0 - loss - 0.05


@pytest.mark.parametrize("seed", SEEDS)
def test_the_armband_migrates_slowly_within_a_recording(seed: int) -> None:
    for effects in (SimulatorEffects.only("armband_migration"), NONE):
        subject, protocol, streams = perform(seed, effects)
        closes = [s for s in protocol.steps if s.instruction == Intent.CLOSE]
        patterns = rises(streams, protocol, Intent.CLOSE)
        shift = centroid(np.mean(patterns[-2:], 0)) - centroid(np.mean(patterns[:2], 0))
        placement = subject.placement(2)
        middle = [((s.start_ns + s.end_ns) / 2 / S) for s in closes]
        early, late = placement.rotation_at(np.array([np.mean(middle[:2]), np.mean(middle[-2:])]))
        expected = float(late - early)
        if effects == NONE:
            assert expected == 0.0
            assert abs(shift) < 0.02
        else:
            assert abs(expected) > 0.04
            assert shift == pytest.approx(expected, rel=0.5)


@pytest.mark.parametrize("seed", SEEDS)
def test_a_re_seat_between_recordings_rotates_and_rescales_the_pattern(seed: int) -> None:
    for effects in (SimulatorEffects.only("device_reseat"), NONE):
        subject = SimulatedSubject(seed, effects)
        patterns, rotations = [], []
        for recording in (2, 3):
            protocol = subject.protocol("complete", recording=recording)
            streams = subject.perform(protocol, recording=recording)
            patterns.append(np.mean(rises(streams, protocol, Intent.CLOSE), 0))
            rotations.append(subject.placement(recording).seat_rotation_channels)
        change = float(np.linalg.norm(unit(patterns[1]) - unit(patterns[0])))
        shift = centroid(patterns[1]) - centroid(patterns[0])
        if effects == NONE:
            assert rotations == [0.0, 0.0]
            assert change < 0.03
            assert abs(shift) < 0.02
        else:
            assert change > 0.05
            assert shift == pytest.approx(rotations[1] - rotations[0], abs=0.12)


def test_switching_effects_changes_no_random_draw() -> None:
    on, off = SimulatedSubject(4), SimulatedSubject(4, NONE)
    assert on.protocol("complete", recording=3) == off.protocol("complete", recording=3)
    assert on.physiology.emg.open_amplitude == off.physiology.emg.open_amplitude
    np.testing.assert_array_equal(on.physiology.emg.floor, off.physiology.emg.floor)
    assert on.placement(3).migration_time_constant_s == off.placement(3).migration_time_constant_s
    a, b = on.session(20.0, script="complete"), off.session(20.0, script="complete")
    np.testing.assert_array_equal(a.labels.intents, b.labels.intents)
    # Condition 1 at rest: only the re-seat's gains and rotation differ, the noise does not.
    assert not np.array_equal(np.asarray(a.emg.values), np.asarray(b.emg.values))


def test_switched_off_effects_have_zero_parameters() -> None:
    physiology = SimulatedSubject(2).physiology
    quiet = subject_with_effects(physiology, NONE)
    assert quiet.emg.open_co_activation == quiet.emg.close_co_activation == 0.0
    assert quiet.arm_off_table.rotation_channels == 0.0
    np.testing.assert_array_equal(quiet.arm_off_table.gains, np.ones(8))
    assert quiet.stretch_reflex == 0.0
    assert quiet.fatigue.amplitude_loss == quiet.fatigue.raw_correlation == 0.0
    assert not np.any(quiet.motor_artefacts.emg_per_speed)
    assert physiology.emg.open_co_activation > 0.0  # the drawn physiology is untouched


def test_effect_names_are_checked() -> None:
    assert SimulatorEffects.only("fatigue").fatigue
    assert not SimulatorEffects.only("fatigue").arm_pose
    with pytest.raises(ValueError, match="unknown simulator effects"):
        SimulatorEffects.only("tremor")
