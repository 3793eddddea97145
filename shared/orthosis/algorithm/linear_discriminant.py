"""Linear discriminant analysis with the paper's exact incremental update (Sec. V-B).

State is the class means, class counts and the maximum-likelihood pooled covariance; priors
are the class proportions n_k / N. ``update`` is the running (Welford) form of a batch refit,
so a stream of updates equals ``fit`` on all the samples (up to rounding).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from orthosis.array_types import FloatArray
from orthosis.errors import InvalidInputError
from orthosis.intents import N_CLASSES

# Design: "a covariance is regularised by at most 1e-6·I on standardised features".
DEFAULT_REGULARISATION = 1e-6


@dataclass(frozen=True)
class LinearDiscriminant:
    """Learned state of one LDA learner.

    ``means`` (3, d); ``class_counts`` (3,) int64; ``covariance`` (d, d), pooled within-class
    scatter divided by N (the maximum-likelihood estimate).
    """

    means: FloatArray
    class_counts: NDArray[np.int64]
    covariance: FloatArray

    @property
    def n_features(self) -> int:
        return int(self.means.shape[1])

    @property
    def n_samples(self) -> int:
        return int(self.class_counts.sum())


@dataclass(frozen=True)
class DiscriminantCoefficients:
    """Linear scores s = x·weights + intercepts: ``weights`` (d, 3), ``intercepts`` (3,)."""

    weights: FloatArray
    intercepts: FloatArray


def fit(features: FloatArray, labels: NDArray[np.integer]) -> LinearDiscriminant:
    """Batch fit on ``features`` (n, d) with integer ``labels`` (n,) in 0..2."""
    features = np.asarray(features, dtype=np.float64)
    labels = np.asarray(labels)
    if features.ndim != 2 or labels.shape != (features.shape[0],):
        raise InvalidInputError(
            f"fit needs features (n, d) and labels (n,), got {features.shape} and {labels.shape}"
        )
    if features.shape[0] == 0:
        raise InvalidInputError("fit needs at least one sample")
    if labels.min() < 0 or labels.max() >= N_CLASSES:
        raise InvalidInputError(f"labels must be in 0..{N_CLASSES - 1}, got {np.unique(labels)}")
    counts = np.bincount(labels, minlength=N_CLASSES).astype(np.int64)
    means = np.zeros((N_CLASSES, features.shape[1]))
    for k in range(N_CLASSES):
        if counts[k]:
            means[k] = features[labels == k].mean(axis=0)
    centred = features - means[labels]
    covariance = centred.T @ centred / features.shape[0]
    return LinearDiscriminant(means=means, class_counts=counts, covariance=covariance)


def update(
    learner: LinearDiscriminant, samples: FloatArray, labels: NDArray[np.integer]
) -> LinearDiscriminant:
    """Apply the paper's update for every sample, as if one at a time in order; returns a new
    learner.

    Per sample z of class k:  μ̃ₖ = (nₖ μₖ + z)/(nₖ+1);
    Σ̃ = N/(N+1) Σ + 1/(N+1) · nₖ/(nₖ+1) (z−μₖ)(z−μₖ)ᵀ.
    Chained over a batch this is the exact merge of scatter matrices (Chan et al.), which we
    compute in one step per class; ``update_one_at_a_time`` is the literal loop, and a test
    holds the two equal.
    """
    samples = np.asarray(samples, dtype=np.float64)
    labels = np.asarray(labels)
    if samples.shape[0] == 0:
        return learner
    means = learner.means.copy()
    counts = learner.class_counts.copy()
    total = int(counts.sum())
    scatter = learner.covariance * total
    for k in np.unique(labels):
        batch = samples[labels == k]
        m_k = batch.shape[0]
        n_k = int(counts[k])
        batch_mean = batch.mean(axis=0)
        centred = batch - batch_mean
        offset = batch_mean - means[k]
        scatter = (
            scatter + centred.T @ centred + (n_k * m_k / (n_k + m_k)) * np.outer(offset, offset)
        )
        means[k] = (n_k * means[k] + m_k * batch_mean) / (n_k + m_k)
        counts[k] = n_k + m_k
    return LinearDiscriminant(
        means=means, class_counts=counts, covariance=scatter / int(counts.sum())
    )


def update_one_at_a_time(
    learner: LinearDiscriminant, samples: FloatArray, labels: NDArray[np.integer]
) -> LinearDiscriminant:
    """The paper's update formula applied literally, sample by sample (reference for tests)."""
    means = learner.means.copy()
    counts = learner.class_counts.copy()
    covariance = learner.covariance.copy()
    total = int(counts.sum())
    for z, k in zip(np.asarray(samples, dtype=np.float64), np.asarray(labels), strict=True):
        n_k = int(counts[k])
        deviation = z - means[k]
        covariance = (total / (total + 1)) * covariance + (
            (1.0 / (total + 1)) * (n_k / (n_k + 1))
        ) * np.outer(deviation, deviation)
        means[k] = (n_k * means[k] + z) / (n_k + 1)
        counts[k] = n_k + 1
        total += 1
    return LinearDiscriminant(means=means, class_counts=counts, covariance=covariance)


def coefficients(
    learner: LinearDiscriminant, regularisation: float = DEFAULT_REGULARISATION
) -> DiscriminantCoefficients:
    """Scores of Gaussian LDA with shared covariance and priors nₖ/N.

    sₖ(x) = xᵀΣ⁻¹μₖ − ½ μₖᵀΣ⁻¹μₖ + log(nₖ/N). A class never seen gets score −∞
    (probability exactly 0) rather than a made-up mean.
    """
    d = learner.n_features
    regularised = learner.covariance + regularisation * np.eye(d)
    weights = np.asarray(np.linalg.solve(regularised, learner.means.T), dtype=np.float64)
    quadratic = np.einsum("kd,dk->k", learner.means, weights)
    counts = learner.class_counts.astype(np.float64)
    log_prior = np.full(N_CLASSES, -np.inf)
    seen = counts > 0
    log_prior[seen] = np.log(counts[seen] / counts.sum())
    intercepts = -0.5 * quadratic + log_prior
    weights[:, ~seen] = 0.0
    return DiscriminantCoefficients(weights=weights, intercepts=intercepts)


def class_probabilities(coef: DiscriminantCoefficients, features: FloatArray) -> FloatArray:
    """Posterior class probabilities, ``features`` (d, m) → (3, m), time along the last axis.

    The sums run feature by feature in a fixed order, with element-wise numpy operations
    only, so a chunk of m samples and m single-sample calls give bit-identical results
    (a BLAS matrix product would not promise that).
    """
    m = features.shape[1]
    scores = np.repeat(coef.intercepts[:, None], m, axis=1)
    for j in range(features.shape[0]):
        scores += coef.weights[j][:, None] * features[j]
    scores -= np.maximum(np.maximum(scores[0], scores[1]), scores[2])
    np.exp(scores, out=scores)
    scores /= scores[0] + scores[1] + scores[2]
    return scores
