"""The per-sample streaming engine and the vectorised batch engine give identical streams."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from orthosis.algorithm_config import AlgorithmConfig, OracleSettings, Thresholds
from orthosis.batch import run_stream
from orthosis.streaming import DeviceStream

from .stream_fixtures import subject_and_ensemble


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
