"""LDA: the incremental update equals a batch refit; probabilities are valid; inputs are pure."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from orthosis.algorithm import linear_discriminant as lda


def labelled_samples(draw: st.DrawFn, n: int, d: int) -> tuple[np.ndarray, np.ndarray]:
    features = draw(
        hnp.arrays(np.float64, (n, d), elements=st.floats(-10, 10, allow_subnormal=False))
    )
    labels = draw(hnp.arrays(np.int64, (n,), elements=st.integers(0, 2)))
    return features, labels


@st.composite
def split_data(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, int]:
    d = draw(st.integers(1, 6))
    n = draw(st.integers(2, 60))
    features, labels = labelled_samples(draw, n, d)
    split = draw(st.integers(1, n - 1))
    return features, labels, split


@settings(max_examples=200, deadline=None)
@given(split_data())
def test_incremental_update_equals_batch_refit(data: tuple[np.ndarray, np.ndarray, int]) -> None:
    features, labels, split = data
    incremental = lda.update(
        lda.fit(features[:split], labels[:split]), features[split:], labels[split:]
    )
    batch = lda.fit(features, labels)
    np.testing.assert_array_equal(incremental.class_counts, batch.class_counts)
    np.testing.assert_allclose(incremental.means, batch.means, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(incremental.covariance, batch.covariance, rtol=1e-9, atol=1e-8)


@settings(max_examples=200, deadline=None)
@given(split_data())
def test_merged_update_equals_the_papers_formula_one_sample_at_a_time(
    data: tuple[np.ndarray, np.ndarray, int],
) -> None:
    features, labels, split = data
    start = lda.fit(features[:split], labels[:split])
    merged = lda.update(start, features[split:], labels[split:])
    literal = lda.update_one_at_a_time(start, features[split:], labels[split:])
    np.testing.assert_array_equal(merged.class_counts, literal.class_counts)
    np.testing.assert_allclose(merged.means, literal.means, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(merged.covariance, literal.covariance, rtol=1e-9, atol=1e-8)


@settings(max_examples=100, deadline=None)
@given(split_data(), st.floats(-50, 50))
def test_probabilities_are_valid(data: tuple[np.ndarray, np.ndarray, int], shift: float) -> None:
    features, labels, _ = data
    coef = lda.coefficients(lda.fit(features, labels))
    probabilities = lda.class_probabilities(coef, (features + shift).T)
    assert probabilities.shape == (3, features.shape[0])
    assert np.all(np.isfinite(probabilities))
    assert np.all((probabilities >= 0) & (probabilities <= 1))
    np.testing.assert_allclose(probabilities.sum(axis=0), 1.0, rtol=1e-12)
    unseen = np.bincount(labels, minlength=3) == 0
    assert np.all(probabilities[unseen] == 0.0)


def test_probabilities_match_the_gaussian_formula_by_hand() -> None:
    # One feature, class means -1 (open), 0 (relax), +1 (close), pooled ML variance 0.25.
    features = np.array([[-0.5], [0.5], [-1.5], [-0.5], [0.5], [1.5]])
    labels = np.array([0, 0, 1, 1, 2, 2])
    learner = lda.fit(features, labels)
    np.testing.assert_allclose(learner.means[:, 0], [0.0, -1.0, 1.0])
    np.testing.assert_allclose(learner.covariance, [[0.25]])
    x = -0.3
    variance = 0.25 + lda.DEFAULT_REGULARISATION
    scores = np.array([(x * mu - mu * mu / 2) / variance for mu in (0.0, -1.0, 1.0)])
    expected = np.exp(scores) / np.exp(scores).sum()
    got = lda.class_probabilities(lda.coefficients(learner), np.array([[x]]))[:, 0]
    np.testing.assert_allclose(got, expected, rtol=1e-12)


def test_priors_follow_the_counts() -> None:
    # A point equidistant from two class means goes to the class seen more often.
    features = np.array([[-1.0], [-1.0], [-1.0], [1.0], [0.0], [-0.1], [0.1]])
    labels = np.array([1, 1, 1, 2, 0, 0, 0])
    probabilities = lda.class_probabilities(
        lda.coefficients(lda.fit(features, labels)), np.zeros((1, 1))
    )
    assert probabilities[0, 0] > probabilities[1, 0]  # relax: 3 of 7 at the point itself
    features_b = np.array([[-1.0], [1.0], [1.0], [1.0]])
    learner = lda.fit(features_b, np.array([1, 2, 2, 2]))
    equidistant = lda.class_probabilities(lda.coefficients(learner), np.zeros((1, 1)))[:, 0]
    assert equidistant[2] > equidistant[1]


def test_inputs_are_never_mutated() -> None:
    rng = np.random.default_rng(3)
    features = rng.normal(size=(40, 4))
    labels = rng.integers(0, 3, size=40)
    features_copy, labels_copy = features.copy(), labels.copy()
    learner = lda.fit(features, labels)
    snapshot = (learner.means.copy(), learner.covariance.copy(), learner.class_counts.copy())
    lda.update(learner, features[:10], labels[:10])
    lda.class_probabilities(lda.coefficients(learner), features.T)
    np.testing.assert_array_equal(features, features_copy)
    np.testing.assert_array_equal(labels, labels_copy)
    for before, after in zip(
        snapshot, (learner.means, learner.covariance, learner.class_counts), strict=True
    ):
        np.testing.assert_array_equal(before, after)


def test_update_with_a_first_sample_of_an_unseen_class() -> None:
    features = np.array([[0.0], [1.0], [2.0]])
    learner = lda.fit(features, np.array([0, 0, 1]))
    updated = lda.update(learner, np.array([[5.0]]), np.array([2]))
    np.testing.assert_allclose(updated.means[2], [5.0])
    np.testing.assert_allclose(updated.covariance, learner.covariance * 3 / 4)
