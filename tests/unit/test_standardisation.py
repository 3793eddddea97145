"""Z-score standardisation: hand-computed fits, constant columns, purity and the document."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from orthosis.algorithm.standardisation import Standardiser
from orthosis.errors import InvalidInputError, ModelFormatError


def test_fit_is_mean_and_population_std() -> None:
    standardiser = Standardiser.fit([[1.0, -2.0], [3.0, 0.0], [5.0, 8.0]])
    # Column 0: mean 3, variance (4 + 0 + 4) / 3; column 1: mean 2, variance (16 + 4 + 36) / 3.
    np.testing.assert_allclose(standardiser.mean, [3.0, 2.0])
    np.testing.assert_allclose(standardiser.scale, [math.sqrt(8 / 3), math.sqrt(56 / 3)])
    np.testing.assert_allclose(
        standardiser.transform([5.0, 2.0]), [2.0 / math.sqrt(8 / 3), 0.0], atol=1e-15
    )


def test_constant_column_gets_scale_one_and_stays_finite() -> None:
    # 0.1 is not exact in binary: the mean of many copies is an ulp off, a naive std ~1e-17.
    features = np.column_stack([np.arange(7.0), np.full(7, 0.1)])
    standardiser = Standardiser.fit(features)
    assert standardiser.scale[1] == 1.0
    transformed = standardiser.transform(features)
    assert np.all(transformed[:, 1] == 0.0)
    assert standardiser.transform([3.0, 2.1])[1] == pytest.approx(2.0)


def test_std_of_rounding_noise_counts_as_zero() -> None:
    # The variance of (0, 1e-238) underflows to exactly 0, a std of 1e-16 is noise.
    standardiser = Standardiser.fit([[0.0, 1.0], [1e-238, 1.0 + 2e-16]])
    np.testing.assert_array_equal(standardiser.scale, [1.0, 1.0])
    assert np.all(np.isfinite(standardiser.transform([[5.0, 3.0]])))


def test_single_training_row_is_all_constant() -> None:
    standardiser = Standardiser.fit([[4.0, -1.0]])
    np.testing.assert_array_equal(standardiser.scale, [1.0, 1.0])
    np.testing.assert_array_equal(standardiser.transform([[5.0, -1.0]]), [[1.0, 0.0]])


def test_transform_keeps_shape_and_never_mutates_input() -> None:
    standardiser = Standardiser(mean=np.array([1.0, 2.0]), scale=np.array([2.0, 4.0]))
    batch = np.array([[3.0, 6.0], [1.0, 2.0]])
    batch.setflags(write=False)  # a read-only input must be fine too
    np.testing.assert_array_equal(standardiser.transform(batch), [[1.0, 1.0], [0.0, 0.0]])
    np.testing.assert_array_equal(batch, [[3.0, 6.0], [1.0, 2.0]])
    vector = [5.0, 10.0]
    assert standardiser.transform(vector).shape == (2,)
    assert vector == [5.0, 10.0]


def test_fitted_statistics_cannot_be_changed_in_place() -> None:
    mean = np.array([1.0, 2.0])
    standardiser = Standardiser(mean=mean, scale=np.array([1.0, 1.0]))
    mean[0] = 100.0  # the caller's array is not the standardiser's
    assert standardiser.mean[0] == 1.0
    with pytest.raises(ValueError, match="read-only"):
        standardiser.mean[0] = 5.0


@settings(max_examples=100, deadline=None)
@given(
    hnp.arrays(
        np.float64,
        st.tuples(st.integers(2, 30), st.integers(1, 6)),
        # Multiples of 1/8 are exact in binary and keep a varying column's std >= 1/16.
        elements=st.integers(-80_000, 80_000).map(lambda k: k / 8),
    )
)
def test_training_data_becomes_zero_mean_unit_std(features: np.ndarray[Any, Any]) -> None:
    standardiser = Standardiser.fit(features)
    transformed = standardiser.transform(features)
    assert np.all(np.isfinite(transformed))
    varying = np.ptp(features, axis=0) > 0
    np.testing.assert_allclose(transformed.mean(axis=0), 0.0, atol=1e-8)
    np.testing.assert_allclose(transformed[:, varying].std(axis=0), 1.0, rtol=1e-8)
    assert np.all(transformed[:, ~varying] == 0.0)


@pytest.mark.parametrize(
    ("features", "expected"),
    [
        (np.empty((0, 3)), r"shape \(n, d\) with n, d >= 1, got \(0, 3\)"),
        ([1.0, 2.0], r"got \(2,\)"),
        ([[1.0, np.nan]], "row 0, column 1 is nan"),
        ([[1.0, 2.0], [np.inf, 0.0]], "row 1, column 0 is inf"),
    ],
)
def test_fit_rejects_bad_training_data(features: Any, expected: str) -> None:
    with pytest.raises(InvalidInputError, match=expected):
        Standardiser.fit(features)


@pytest.mark.parametrize(
    ("features", "expected"),
    [([1.0, 2.0, 3.0], r"shape \(3,\) do not have 2 columns"), ([np.nan, 1.0], "nan")],
)
def test_transform_rejects_bad_features(features: Any, expected: str) -> None:
    standardiser = Standardiser(mean=np.zeros(2), scale=np.ones(2))
    with pytest.raises(InvalidInputError, match=expected):
        standardiser.transform(features)


def test_document_round_trips_exactly_through_json() -> None:
    rng = np.random.default_rng(7)
    standardiser = Standardiser.fit(rng.normal(size=(50, 4)) * [1.0, 1e-3, 1e3, 0.1])
    document = json.loads(json.dumps(standardiser.to_dict()))
    restored = Standardiser.from_dict(document)
    assert np.array_equal(restored.mean, standardiser.mean)
    assert np.array_equal(restored.scale, standardiser.scale)


@pytest.mark.parametrize(
    ("document", "expected"),
    [
        ([1.0], "expected an object, got list"),
        ({"scale": [1.0]}, "missing field 'mean'"),
        ({"mean": [0.0]}, "missing field 'scale'"),
        ({"mean": [0.0], "scale": [1.0], "offset": 3}, "unknown field 'offset'"),
        ({"mean": "0", "scale": [1.0]}, "field 'mean': expected a non-empty list"),
        ({"mean": [], "scale": []}, "field 'mean': expected a non-empty list"),
        ({"mean": [0.0, "1"], "scale": [1.0, 1.0]}, "field 'mean': '1' is not a number"),
        ({"mean": [True], "scale": [1.0]}, "field 'mean': True is not a number"),
        ({"mean": [0.0], "scale": [math.nan]}, "field 'scale': nan is not finite"),
        ({"mean": [0.0, 1.0], "scale": [1.0]}, "field 'scale': 1 values, but 'mean' has 2"),
        ({"mean": [0.0], "scale": [0.0]}, r"field 'scale': 0.0 is not > 0"),
        ({"mean": [0.0], "scale": [-2]}, r"field 'scale': -2.0 is not > 0"),
    ],
)
def test_bad_documents_name_the_field(document: Any, expected: str) -> None:
    with pytest.raises(ModelFormatError, match=expected):
        Standardiser.from_dict(document)
