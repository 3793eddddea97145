"""The per-sample streaming engine and the vectorised batch engine give identical streams."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from orthosis.algorithm.algorithm_config import AlgorithmConfig, OracleSettings, Thresholds
from orthosis.algorithm.armband_alignment import (
    AlignmentModel,
    AlignmentSettings,
    ArmbandAligner,
    align_stream,
    fit_alignment_model,
)
from orthosis.algorithm.batch import run_stream
from orthosis.algorithm.ensemble import Ensemble, fit_ensemble, random_subsets
from orthosis.algorithm.standardisation import Standardiser
from orthosis.algorithm.streaming import DeviceStream

from .stream_fixtures import SyntheticSubject, subject_and_ensemble


def run_per_sample(stream: DeviceStream, features: np.ndarray) -> tuple[np.ndarray, ...]:
    outputs = [stream.step(row) for row in features]
    return (
        np.array([o.intent for o in outputs]),
        np.array([o.command for o in outputs]),
        np.stack([o.ensemble for o in outputs], axis=1),
        np.stack([o.entropies for o in outputs], axis=1),
    )


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 3000),
    pool_size=st.sampled_from([1, 7, 50, 200]),
    adapt=st.booleans(),
    threshold=st.floats(0.0, 0.9),
    unconfident=st.sampled_from([0.8, 0.3]),
    chunk_ticks=st.sampled_from([1, 5, 26, 64, 4096]),
)
def test_streaming_equals_batch(
    seed: int,
    n: int,
    pool_size: int,
    adapt: bool,
    threshold: float,
    unconfident: float,
    chunk_ticks: int,
) -> None:
    rng = np.random.default_rng(seed)
    subject, ensemble = subject_and_ensemble(rng)
    features, _ = subject.stream(rng, n)
    config = AlgorithmConfig(
        adapt=adapt,
        # A low 'unconfident' bound makes updates frequent, so chunks are cut often.
        oracle=OracleSettings(pool_size=pool_size, unconfident_entropy=unconfident),
        thresholds=Thresholds(relax=threshold, open=threshold, close=threshold),
    )
    batch = run_stream(ensemble, config, features, chunk_ticks=chunk_ticks)
    stream = DeviceStream(ensemble, config)
    intents, commands, combined, entropies = run_per_sample(stream, features)
    np.testing.assert_array_equal(intents, batch.intents)
    np.testing.assert_array_equal(commands, batch.commands)
    np.testing.assert_array_equal(combined, batch.ensemble)
    np.testing.assert_array_equal(entropies, batch.entropies)
    assert stream.oracle.oracle_updates == batch.oracle_updates


def test_dssm_updates_happen_on_a_drifting_stream() -> None:
    """Guards the equality test above against passing vacuously with no updates at all."""
    rng = np.random.default_rng(9)  # a draw whose weak learner is unconfident (fixture)
    subject, ensemble = subject_and_ensemble(rng)
    features, _ = subject.stream(rng, 5000)
    result = run_stream(ensemble, AlgorithmConfig(), features)
    assert result.oracle_updates >= 3
    grown = [
        after.n_samples - before.n_samples
        for before, after in zip(ensemble.learners, result.final_ensemble.learners, strict=True)
    ]
    assert sum(grown) >= 3 * 200  # each update consumed a full pool of 200 samples


@pytest.mark.parametrize("split", [1, 25, 26, 400, 1999])
def test_restore_mid_stream_continues_identically(split: int) -> None:
    rng = np.random.default_rng(11)
    subject, ensemble = subject_and_ensemble(rng)
    features, _ = subject.stream(rng, 2000)
    config = AlgorithmConfig(oracle=OracleSettings(pool_size=50))
    reference = DeviceStream(ensemble, config)
    expected = run_per_sample(reference, features)

    first = DeviceStream(ensemble, config)
    head = run_per_sample(first, features[:split])
    saved = json.loads(json.dumps(first.to_dict()))
    resumed = DeviceStream.from_dict(saved, config)
    tail = run_per_sample(resumed, features[split:])
    for whole, a, b in zip(expected, head, tail, strict=True):
        np.testing.assert_array_equal(whole, np.concatenate([a, b], axis=-1))
    assert resumed.oracle.oracle_updates == reference.oracle.oracle_updates


# --- aligned-dssm: the armband re-alignment in front of the ensemble -------------------------


def rotated_stream(
    seed: int, n: int, rotation: int, rotate_at: float, settings: AlignmentSettings
) -> tuple[Ensemble, AlignmentModel, np.ndarray]:
    """A subject whose first 8 features are the EMG channels; from ``rotate_at`` · n on the
    armband sits turned by ``rotation`` electrodes. Returns the ensemble and alignment model
    fitted on unturned calibration data, and the standardised test stream."""
    rng = np.random.default_rng(seed)
    subject = SyntheticSubject.draw(rng)
    calibration, labels = subject.stream(rng, 600, drift_scale=0.0)
    while np.unique(labels).size < 3:  # a calibration shows every intent
        calibration, labels = subject.stream(rng, 600, drift_scale=0.0)
    raw_calibration = calibration * 3.0 + 10.0  # not already standard: exercise the scales
    standardiser = Standardiser.fit(raw_calibration)
    standardised = standardiser.transform(raw_calibration)
    ensemble = fit_ensemble(standardised, labels, random_subsets(11, rng))
    alignment = fit_alignment_model(
        standardised, labels, tuple(range(8)), standardiser.mean, standardiser.scale, settings
    )
    raw, _ = subject.stream(rng, n, drift_scale=0.3)
    raw = raw * 3.0 + 10.0
    start = int(rotate_at * n)
    raw[start:, :8] = np.roll(raw[start:, :8], rotation, axis=1)
    return ensemble, alignment, standardiser.transform(raw)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 2500),
    block_ticks=st.sampled_from([1, 7, 50]),
    threshold=st.sampled_from([5.0, 50.0, 200.0]),
    fit_margin=st.sampled_from([None, 0.5, 2.0]),
    rotation=st.integers(0, 7),
    rotate_at=st.floats(0.0, 1.0),
    initial_shift=st.integers(0, 7),
    pool_size=st.sampled_from([7, 200]),
    chunk_ticks=st.sampled_from([1, 64, 4096]),
)
def test_aligned_streaming_equals_batch(
    seed: int,
    n: int,
    block_ticks: int,
    threshold: float,
    fit_margin: float | None,
    rotation: int,
    rotate_at: float,
    initial_shift: int,
    pool_size: int,
    chunk_ticks: int,
) -> None:
    alignment_settings = AlignmentSettings(
        block_ticks=block_ticks, threshold_nats=threshold, fit_margin=fit_margin
    )
    ensemble, alignment, features = rotated_stream(seed, n, rotation, rotate_at, alignment_settings)
    config = AlgorithmConfig(oracle=OracleSettings(pool_size=pool_size, unconfident_entropy=0.3))
    aligned = align_stream(alignment, alignment_settings, features, initial_shift)
    batch = run_stream(ensemble, config, aligned.features, chunk_ticks=chunk_ticks)
    aligner = ArmbandAligner(alignment, alignment_settings, initial_shift)
    stream = DeviceStream(ensemble, config, aligner)
    intents, commands, combined, entropies = run_per_sample(stream, features)
    np.testing.assert_array_equal(intents, batch.intents)
    np.testing.assert_array_equal(commands, batch.commands)
    np.testing.assert_array_equal(combined, batch.ensemble)
    np.testing.assert_array_equal(entropies, batch.entropies)
    assert stream.oracle.oracle_updates == batch.oracle_updates
    assert tuple(stream.realignments) == aligned.realignments


def test_the_aligner_finds_the_rotation_and_never_fires_without_one() -> None:
    """Guards the equality test against passing with no re-alignment at all, and checks the
    estimate: turning the armband by r electrodes is undone by a shift of −r. The fit gate is
    wide here: the simulated drift (drift_scale 0.3) leaves even the right shift's fit at the
    edge of the default gate (the limitation test below)."""
    alignment_settings = AlignmentSettings(fit_margin=2.0)
    for rotation in range(8):
        _, alignment, features = rotated_stream(3, 3000, rotation, 0.3, alignment_settings)
        aligned = align_stream(alignment, alignment_settings, features)
        if rotation == 0:
            assert aligned.realignments == ()
        else:
            assert aligned.realignments, f"rotation {rotation} not detected"
            assert aligned.realignments[-1].shift == (-rotation) % 8
            assert aligned.realignments[0].tick >= 900  # not before the armband turned


def test_the_default_fit_gate_misses_a_turn_on_top_of_strong_drift() -> None:
    """A known limitation, kept visible: with the simulator's drift the right shift fits no
    better than the default gate's level, so the turn is not undone."""
    alignment_settings = AlignmentSettings()
    _, alignment, features = rotated_stream(3, 3000, 1, 0.3, alignment_settings)
    assert align_stream(alignment, alignment_settings, features).realignments == ()


@pytest.mark.parametrize("split", [1, 49, 50, 951, 1999])
def test_aligned_restore_mid_stream_continues_identically(split: int) -> None:
    alignment_settings = AlignmentSettings(threshold_nats=50.0, fit_margin=2.0)
    ensemble, alignment, features = rotated_stream(5, 2000, 3, 0.25, alignment_settings)
    config = AlgorithmConfig(oracle=OracleSettings(pool_size=50))
    reference = DeviceStream(ensemble, config, ArmbandAligner(alignment, alignment_settings))
    expected = run_per_sample(reference, features)
    assert reference.realignments

    first = DeviceStream(ensemble, config, ArmbandAligner(alignment, alignment_settings))
    head = run_per_sample(first, features[:split])
    saved = json.loads(json.dumps(first.to_dict()))
    resumed = DeviceStream.from_dict(saved, config, ArmbandAligner(alignment, alignment_settings))
    tail = run_per_sample(resumed, features[split:])
    for whole, a, b in zip(expected, head, tail, strict=True):
        np.testing.assert_array_equal(whole, np.concatenate([a, b], axis=-1))
    assert first.realignments + resumed.realignments == reference.realignments
