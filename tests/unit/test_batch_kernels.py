"""The batch engine's compiled kernels against the numpy operations they replace."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from orthosis.algorithm.batch_kernels import moving_median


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
