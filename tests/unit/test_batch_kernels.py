"""The batch engine's compiled kernels against the numpy operations they replace, and the
batch engine at the edges of its input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from orthosis.algorithm.algorithm_config import AlgorithmConfig, OracleSettings
from orthosis.algorithm.batch import run_stream
from orthosis.algorithm.streaming import DeviceStream
from orthosis.errors import InvalidInputError
from orthosis.kernels.batch_kernels import moving_median

from .stream_fixtures import subject_and_ensemble


def reference_median(values: np.ndarray, span: int) -> np.ndarray:
    """What the per-sample engine computes: np.median over the trailing window."""
    return np.stack(
        [
            np.median(values[..., max(0, t - span + 1) : t + 1], axis=-1)
            for t in range(values.shape[-1])
        ],
        axis=-1,
    )


# Few distinct values force ties; NaNs where np.median propagates them.
VALUES = st.one_of(
    st.sampled_from([0.0, 0.25, 0.5, 1.0, 1e-300]),
    st.floats(0.0, 1.0),
)


@settings(max_examples=200, deadline=None)
@given(
    values=hnp.arrays(
        np.float64, st.tuples(st.integers(1, 3), st.integers(1, 90)), elements=VALUES
    ),
    span=st.integers(1, 30),
    first=st.integers(0, 90),
)
def test_moving_median_is_np_median_bit_for_bit(values: np.ndarray, span: int, first: int) -> None:
    first = min(first, values.shape[1] - 1)
    expected = reference_median(values, span)[:, first:]
    np.testing.assert_array_equal(moving_median(values, span, first)[:, first:], expected)


@pytest.mark.parametrize("nan_at", [0, 5, 30, 59])
def test_a_nan_makes_every_window_holding_it_nan(nan_at: int) -> None:
    values = np.random.default_rng(nan_at).random((2, 60))
    values[:, nan_at] = np.nan
    result = moving_median(values, 26)
    expected = reference_median(values, 26)
    np.testing.assert_array_equal(result, expected)
    assert np.isnan(result[:, nan_at : nan_at + 26]).all()


def test_even_window_is_the_mean_of_the_middle_two() -> None:
    # (a + b) / 2, not a + (b − a) / 2: the two differ in the last bit for these values.
    a, b = 0.1, 0.7000000000000001
    values = np.array([[a, b]])
    assert moving_median(values, 2)[0, 1] == (a + b) / 2 == np.median(values)


@pytest.mark.parametrize("adapt", [False, True])
def test_a_nan_feature_gives_the_per_sample_engines_outputs(adapt: bool) -> None:
    """Features are validated upstream; should a NaN pass, both engines still agree."""
    rng = np.random.default_rng(3)
    subject, ensemble = subject_and_ensemble(rng)
    features, _ = subject.stream(rng, 400)
    features[[7, 150, 151], 0] = np.nan
    config = AlgorithmConfig(adapt=adapt, oracle=OracleSettings(pool_size=20))
    batch = run_stream(ensemble, config, features, chunk_ticks=64)
    stream = DeviceStream(ensemble, config)
    outputs = [stream.step(row) for row in features]
    np.testing.assert_array_equal([o.intent for o in outputs], batch.intents)
    np.testing.assert_array_equal(np.stack([o.entropies for o in outputs], axis=1), batch.entropies)
    np.testing.assert_array_equal(np.stack([o.ensemble for o in outputs], axis=1), batch.ensemble)
    assert np.isnan(batch.entropies).any()
    assert stream.oracle.oracle_updates == batch.oracle_updates


def test_chunk_ticks_must_be_positive() -> None:
    rng = np.random.default_rng(4)
    subject, ensemble = subject_and_ensemble(rng)
    features, _ = subject.stream(rng, 10)
    with pytest.raises(InvalidInputError, match="chunk_ticks"):
        run_stream(ensemble, AlgorithmConfig(), features, chunk_ticks=0)
