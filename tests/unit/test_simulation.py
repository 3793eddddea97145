"""The simulated subject: seeded determinism, block-by-block generation equal to one-shot,
labels and motor following the paper's protocols, recordings that differ as repeated
recordings do, and a calibration that trains a model which works on a fresh free session.
Each effect's presence is tested in test_simulator_effects.py."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from numpy.typing import NDArray

from orthosis.algorithm.methods import train
from orthosis.features.feature_stage import EmgKind, SampleStream
from orthosis.intents import Intent, motor_commands
from orthosis.protocols import Condition
from orthosis.sim.simulated_subject import (
    LabelStream,
    Script,
    SimulatedStreams,
    SimulatedSubject,
    calibration_recording,
    streams_to_recording,
)
from orthosis.studies.evaluation import run_model
from orthosis.studies.metrics import motor_command_accuracy

MS = 1_000_000


def concatenate(blocks: list[SimulatedStreams]) -> SimulatedStreams:
    """Consecutive blocks of one session as one stretch."""
    if not blocks:
        raise ValueError("no blocks to concatenate")

    def joined(streams: list[SampleStream]) -> SampleStream:
        return SampleStream(
            np.concatenate([np.asarray(s.times_ns) for s in streams]),
            np.concatenate([np.asarray(s.values) for s in streams]),
        )

    return SimulatedStreams(
        emg_kind=blocks[0].emg_kind,
        emg=joined([b.emg for b in blocks]),
        motor=joined([b.motor for b in blocks]),
        joint_angle=joined([b.joint_angle for b in blocks]),
        pressure=joined([b.pressure for b in blocks]),
        labels=LabelStream(
            np.concatenate([b.labels.tick_times_ns for b in blocks]),
            np.concatenate([b.labels.intents for b in blocks]),
        ),
    )


def arrays(streams: SimulatedStreams) -> list[NDArray[np.generic]]:
    return [
        np.asarray(part)
        for stream in (streams.emg, streams.motor, streams.joint_angle, streams.pressure)
        for part in (stream.times_ns, stream.values)
    ] + [streams.labels.tick_times_ns, streams.labels.intents]


def assert_same(a: SimulatedStreams, b: SimulatedStreams) -> None:
    assert a.emg_kind == b.emg_kind
    for left, right in zip(arrays(a), arrays(b), strict=True):
        assert left.dtype == right.dtype
        np.testing.assert_array_equal(left, right)


def holds(intents: NDArray[np.int8]) -> list[tuple[int, int, int]]:
    """(intent, first tick, length in ticks) of each run of equal labels."""
    runs, start = [], 0
    for intent, group in itertools.groupby(intents.tolist()):
        length = len(list(group))
        runs.append((intent, start, length))
        start += length
    return runs


SCRIPTS = ["free", "abbreviated", "complete"]


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize("emg_kind", ["envelope", "raw"])
def test_a_seed_gives_the_same_session_and_another_seed_another(
    script: Script, emg_kind: EmgKind
) -> None:
    first = SimulatedSubject(7).session(3.0, script=script, emg_kind=emg_kind)
    assert_same(first, SimulatedSubject(7).session(3.0, script=script, emg_kind=emg_kind))
    other = SimulatedSubject(8).session(3.0, script=script, emg_kind=emg_kind)
    assert not np.array_equal(np.asarray(first.emg.values), np.asarray(other.emg.values))


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize("emg_kind", ["envelope", "raw"])
def test_block_by_block_equals_one_shot(script: Script, emg_kind: EmgKind) -> None:
    subject = SimulatedSubject(3)
    generator = subject.generator(script=script, emg_kind=emg_kind, start_time_ns=0)
    blocks = [generator.next_block(d) for d in (1.23, 0.01, 0.0, 0.77, 7.99)]
    assert generator.time_ns == 10_000 * MS
    assert_same(concatenate(blocks), subject.session(10.0, script=script, emg_kind=emg_kind))


@pytest.mark.parametrize("emg_kind", ["envelope", "raw"])
def test_a_whole_complete_recording_in_blocks_equals_one_shot(emg_kind: EmgKind) -> None:
    """Across condition changes, fatigue, migration and motor moves, and past the end."""
    subject = SimulatedSubject(2)
    protocol = subject.protocol("complete", recording=3)
    generator = subject.generator(script="complete", emg_kind=emg_kind, recording=3)
    blocks = [generator.next_block(1.0) for _ in range(round(protocol.duration_s) + 3)]
    whole = subject.session(len(blocks) * 1.0, script="complete", emg_kind=emg_kind, recording=3)
    assert_same(concatenate(blocks), whole)
    performed = subject.perform(protocol, recording=3, emg_kind=emg_kind)
    n = performed.labels.intents.shape[0]
    np.testing.assert_array_equal(performed.labels.intents, whole.labels.intents[:n])
    np.testing.assert_array_equal(whole.labels.intents[n:], int(Intent.RELAX))  # then relaxed


def test_a_later_start_shifts_the_times_only() -> None:
    subject = SimulatedSubject(4)
    shifted = subject.session(2.0, start_time_ns=5_000 * MS)
    base = subject.session(2.0)
    np.testing.assert_array_equal(
        np.asarray(shifted.emg.times_ns), np.asarray(base.emg.times_ns) + 5_000 * MS
    )
    np.testing.assert_array_equal(np.asarray(shifted.emg.values), np.asarray(base.emg.values))
    np.testing.assert_array_equal(shifted.labels.intents, base.labels.intents)


@pytest.mark.parametrize(("emg_kind", "emg_period_ms"), [("envelope", 20), ("raw", 5)])
def test_rates_shapes_and_ranges(emg_kind: EmgKind, emg_period_ms: int) -> None:
    streams = SimulatedSubject(5).session(4.0, emg_kind=emg_kind, start_time_ns=100 * MS)
    emg_times, emg = np.asarray(streams.emg.times_ns), np.asarray(streams.emg.values)
    assert emg.shape == (4_000 // emg_period_ms, 8)
    np.testing.assert_array_equal(np.diff(emg_times), emg_period_ms * MS)
    assert emg_times[0] == 100 * MS
    np.testing.assert_array_equal(emg, np.round(emg))  # the Myo sends integers
    if emg_kind == "raw":
        assert emg.min() >= -128
        assert emg.max() <= 127
    else:
        assert emg.min() >= 0
    for stream in (streams.motor, streams.joint_angle, streams.pressure):
        np.testing.assert_array_equal(
            np.asarray(stream.times_ns), 100 * MS + np.arange(400) * 10 * MS
        )
        assert np.all(np.isfinite(np.asarray(stream.values)))
    np.testing.assert_array_equal(streams.labels.tick_times_ns, np.asarray(streams.motor.times_ns))


def test_labels_and_motor_follow_the_abbreviated_protocol() -> None:
    for seed in range(1, 6):
        subject = SimulatedSubject(seed)
        duration = subject.abbreviated_duration_s
        streams = subject.session(duration + 3.0, script="abbreviated")
        runs = holds(streams.labels.intents)
        cycles = (len(runs) - 1) // 4
        assert cycles in (3, 4), runs
        relax, opening, closing = int(Intent.RELAX), int(Intent.OPEN), int(Intent.CLOSE)
        expected = [relax] + [opening, relax, closing, relax] * cycles
        assert [intent for intent, _, _ in runs] == expected
        assert runs[-1][1] + runs[-1][2] == round((duration + 3.0) * 100)
        motor = np.asarray(streams.motor.values)
        assert abs(motor[0]) < 50  # the protocol starts with the tendon extended
        for intent, start, length in runs[1:-1]:
            if intent == relax:
                continue
            # The motor stays until about a second after the instruction, then moves fully.
            moved = int(np.flatnonzero(np.abs(motor[start:] - motor[start]) > 100)[0])
            assert 70 <= moved <= 140, (seed, intent, moved)
            end = motor[start + length - 1]
            assert end > 5_000 if intent == opening else abs(end) < 50


def test_free_sessions_hold_each_intent_two_to_five_seconds() -> None:
    streams = SimulatedSubject(2).session(300.0)
    runs = holds(streams.labels.intents)
    assert {intent for intent, _, _ in runs} == {0, 1, 2}
    assert all(200 <= length <= 500 for _, _, length in runs[:-1])
    assert all(a[0] != b[0] for a, b in itertools.pairwise(runs))


def test_open_and_close_activate_different_channels_with_co_activation() -> None:
    recording = calibration_recording(6)
    assert recording.labels is not None
    emg = recording.features[:, :8]
    mean = {intent: emg[recording.labels == intent].mean(axis=0) for intent in Intent}
    open_rise = mean[Intent.OPEN] - mean[Intent.RELAX]
    close_rise = mean[Intent.CLOSE] - mean[Intent.RELAX]
    assert np.argmax(open_rise) != np.argmax(close_rise)
    # Opening also drives the flexors (co-activation): the close pattern's top channel rises.
    assert open_rise[np.argmax(close_rise)] > 3.0


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_calibration_recording_is_labelled_multimodal_and_deterministic(seed: int) -> None:
    recording = calibration_recording(seed)
    assert recording.feature_names == (
        "e1", "e2", "e3", "e4", "e5", "e6", "e7", "e8", "motor", "d_joint", "d_pressure",
    )  # fmt: skip
    assert recording.labels is not None
    assert set(np.unique(recording.labels)) == {0, 1, 2}
    subject = SimulatedSubject(seed)
    emg_times = np.asarray(
        subject.session(subject.abbreviated_duration_s, script="abbreviated").emg.times_ns
    )
    # EMG drives the ticks: the recording ends at the last 50 Hz envelope frame, so a
    # protocol of an even number of ticks loses its very last one.
    assert recording.n_ticks == emg_times[-1] // (10 * MS) + 1
    assert recording.n_ticks in (
        round(subject.abbreviated_duration_s * 100) - 1,
        round(subject.abbreviated_duration_s * 100),
    )
    np.testing.assert_array_equal(recording.features, calibration_recording(seed).features)


def test_recordings_of_a_subject_differ_but_share_its_physiology() -> None:
    subject = SimulatedSubject(5)
    second, third = (
        subject.protocol("complete", recording=2),
        subject.protocol("complete", recording=3),
    )
    assert second != third  # the experimenter's timing differs between recordings
    assert (
        subject.placement(2).seat_rotation_channels != subject.placement(3).seat_rotation_channels
    )
    a, b = subject.session(5.0, recording=2), subject.session(5.0, recording=3)
    assert not np.array_equal(np.asarray(a.emg.values), np.asarray(b.emg.values))
    # A calibration and a free session of one recording are one wearing: same placement.
    assert (
        subject.placement(0).seat_gains.tolist()
        == SimulatedSubject(5).placement(0).seat_gains.tolist()
    )


def test_the_complete_protocol_moves_the_motor_only_in_condition_three() -> None:
    subject = SimulatedSubject(4)
    protocol = subject.protocol("complete", recording=2)
    streams = subject.perform(protocol, recording=2)
    times, motor = np.asarray(streams.motor.times_ns), np.asarray(streams.motor.values)
    conditions = protocol.conditions_at(times)
    motor_off = conditions != int(Condition.ARM_OFF_TABLE_MOTOR_ON)
    assert np.all(motor[motor_off] == motor[0])  # the motor is off: the encoder stands still
    assert motor[~motor_off].max() > 5_000
    joint = np.asarray(streams.joint_angle.values)
    hand = subject.parameters.hand
    # Unaided the subject never extends fully; the retracted tendon does it for them.
    assert joint[motor_off].min() > hand.rest_rad - hand.open_range_rad - 0.05
    assert joint[~motor_off].min() < hand.device_open_rad + 0.05
    assert joint[motor_off].max() > hand.fist_rad - 0.05  # but they close fully


@pytest.mark.parametrize("method", ["se-partial", "sm-partial"])
def test_a_model_calibrated_on_the_subject_controls_a_fresh_free_session(method: str) -> None:
    model = train(method, calibration_recording(1), seed=1)  # type: ignore[arg-type]
    session = SimulatedSubject(1).session(120.0, script="free")
    test = streams_to_recording(session, "free")
    assert test.labels is not None
    accuracy = motor_command_accuracy(run_model(model, test).commands, test.labels)
    truth = motor_commands(test.labels)
    constant = max(float(truth.mean()), 1.0 - float(truth.mean()))
    assert accuracy > 0.8
    assert accuracy > constant + 0.15


def test_bad_arguments_are_refused() -> None:
    subject = SimulatedSubject(1)
    with pytest.raises(ValueError, match="multiple of 10 ms"):
        subject.session(1.0, start_time_ns=3 * MS)
    with pytest.raises(ValueError, match="multiple of 10 ms"):
        subject.session(0.015)
