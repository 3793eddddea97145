"""The ensemble of LDA learners over feature subsets, and the per-tick kernels shared by the
streaming and the batch engines: learner probabilities, base-3 entropy, ensemble correction,
thresholds with hold-previous, and the disagreement oracle's labelling rule.

Every kernel works on arrays with time along the last axis and only element-wise numpy
operations in a fixed order, so one tick and a chunk of ticks give bit-identical results.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from orthosis.algorithm import linear_discriminant
from orthosis.algorithm.linear_discriminant import DiscriminantCoefficients, LinearDiscriminant
from orthosis.array_types import FloatArray
from orthosis.errors import InvalidInputError
from orthosis.intents import N_CLASSES

Subsets = tuple[tuple[int, ...], ...]
_LN3 = math.log(3.0)
NO_LABEL = -1


@dataclass(frozen=True)
class Ensemble:
    """η learners; learner i sees the feature columns ``subsets[i]`` of the vector x_t."""

    subsets: Subsets
    learners: tuple[LinearDiscriminant, ...]

    def __post_init__(self) -> None:
        if len(self.subsets) != len(self.learners) or not self.subsets:
            raise InvalidInputError(
                f"ensemble needs one subset per learner, got {len(self.subsets)} subsets "
                f"and {len(self.learners)} learners"
            )
        for subset, learner in zip(self.subsets, self.learners, strict=True):
            if len(subset) != learner.n_features:
                raise InvalidInputError(
                    f"subset {subset} has {len(subset)} features, its learner {learner.n_features}"
                )

    @property
    def size(self) -> int:
        return len(self.learners)

    def coefficients(self, regularisation: float) -> tuple[DiscriminantCoefficients, ...]:
        return tuple(linear_discriminant.coefficients(x, regularisation) for x in self.learners)

    def stacked(self, regularisation: float) -> StackedCoefficients:
        n_features = max(max(subset) for subset in self.subsets) + 1
        return stack_coefficients(self.coefficients(regularisation), self.subsets, n_features)


def fit_ensemble(
    features: FloatArray, labels: NDArray[np.integer], subsets: Sequence[Sequence[int]]
) -> Ensemble:
    """Fit one learner per subset on standardised ``features`` (n, d)."""
    n_features = features.shape[1]
    checked: list[tuple[int, ...]] = []
    for subset in subsets:
        chosen = tuple(int(i) for i in subset)
        if not chosen or len(set(chosen)) != len(chosen):
            raise InvalidInputError(f"feature subset {list(subset)} is empty or repeats an index")
        if min(chosen) < 0 or max(chosen) >= n_features:
            raise InvalidInputError(
                f"feature subset {list(subset)} indexes outside the {n_features} features"
            )
        checked.append(chosen)
    learners = tuple(linear_discriminant.fit(features[:, list(s)], labels) for s in checked)
    return Ensemble(subsets=tuple(checked), learners=learners)


def random_subsets(
    n_features: int,
    rng: np.random.Generator,
    *,
    ensemble_sizes: tuple[int, int] = (5, 10),
) -> Subsets:
    """SM-/DSSM-partial subsets: η uniform in 5..10 (paper), each learner a random subset.

    The paper leaves the subset size open. Ours is uniform in ⌈d/3⌉..⌈2d/3⌉ features drawn
    without replacement (docs/algorithm.md): large enough that a learner sees several
    channels, small enough that learners differ and can disagree. With d = 1 every learner
    sees that one feature.
    """
    low, high = ensemble_sizes
    eta = int(rng.integers(low, high + 1))
    smallest = max(1, math.ceil(n_features / 3))
    largest = max(smallest, math.ceil(2 * n_features / 3))
    subsets = []
    for _ in range(eta):
        size = int(rng.integers(smallest, largest + 1))
        subsets.append(tuple(sorted(int(i) for i in rng.choice(n_features, size, replace=False))))
    return tuple(subsets)


@dataclass(frozen=True)
class StackedCoefficients:
    """Every learner's discriminant in one dense tensor, built once per model version:
    ``weights`` (η, 3, d) — zero outside the learner's subset — ``intercepts`` (η, 3, 1), and
    ``used`` the feature indices any learner reads."""

    weights: FloatArray
    intercepts: FloatArray
    used: NDArray[np.int64]

    def rows(self, learners: Sequence[int]) -> StackedCoefficients:
        """The same for a subset of the learners (to recompute only those)."""
        index = list(learners)
        weights = self.weights[index]
        return StackedCoefficients(
            weights, self.intercepts[index], np.flatnonzero(weights.any(axis=(0, 1)))
        )


def stack_coefficients(
    coefs: Sequence[DiscriminantCoefficients], subsets: Subsets, n_features: int
) -> StackedCoefficients:
    weights = np.zeros((len(coefs), N_CLASSES, n_features))
    intercepts = np.empty((len(coefs), N_CLASSES, 1))
    for i, (coef, subset) in enumerate(zip(coefs, subsets, strict=True)):
        weights[i][:, list(subset)] = coef.weights.T
        intercepts[i, :, 0] = coef.intercepts
    return StackedCoefficients(weights, intercepts, np.flatnonzero(weights.any(axis=(0, 1))))


def learner_probabilities(stacked: StackedCoefficients, features: FloatArray) -> FloatArray:
    """Raw Φⁱ of every learner: standardised ``features`` (d, m) → (η, 3, m).

    All learners at once, summing feature by feature with element-wise operations only, so
    one tick and a chunk give bit-identical results (a BLAS product's summation order may
    depend on the batch size); a zero weight outside a learner's subset adds nothing.
    """
    scores = np.repeat(stacked.intercepts, features.shape[1], axis=2)
    for j in stacked.used:
        scores += stacked.weights[:, :, j, None] * features[j]
    scores -= np.maximum(np.maximum(scores[:, 0], scores[:, 1]), scores[:, 2])[:, None]
    np.exp(scores, out=scores)
    scores /= (scores[:, 0] + scores[:, 1] + scores[:, 2])[:, None]
    return scores


def entropy(filtered: FloatArray) -> FloatArray:
    """Eⁱ = −Σ Φ̂ⁱ log₃ Φ̂ⁱ with 0·log 0 = 0: (η, 3, m) → (η, m)."""
    terms = np.zeros_like(filtered)
    np.log(filtered, out=terms, where=filtered > 0)
    terms *= filtered
    result: FloatArray = -(terms[:, 0] + terms[:, 1] + terms[:, 2]) / _LN3
    return result


def combine(filtered: FloatArray, entropies: FloatArray, correction_entropy: float) -> FloatArray:
    """Φ̄ = (1/η) Σ_{i: Eⁱ < 0.6} Φ̂ⁱ, or the mean of all learners if none qualifies.

    (η, 3, m), (η, m) → (3, m). The divisor stays η, as the paper writes it.
    """
    eta = filtered.shape[0]
    selected = entropies < correction_entropy  # (η, m)
    selected[:, ~selected.any(axis=0)] = True
    total: FloatArray = np.zeros(filtered.shape[1:])
    for i in range(eta):
        total += np.where(selected[i], filtered[i], 0.0)
    total /= eta
    return total


def class_argmax(probabilities: FloatArray) -> NDArray[np.int64]:
    """np.argmax over the class axis (length 3, axis 0 or -2), first maximum on ties.

    Written as comparisons because numpy's argmax along a non-last axis is slow here.
    """
    p0, p1, p2 = np.moveaxis(probabilities, -2 if probabilities.ndim > 2 else 0, 0)
    return np.where((p0 >= p1) & (p0 >= p2), 0, np.where(p1 >= p2, 1, 2))


def threshold_intents(
    ensemble_probabilities: FloatArray, thresholds: tuple[float, float, float], previous: int
) -> NDArray[np.int8]:
    """c = argmax Φ̄; the intent is c if Φ̄[c] > L^c, else the previous intent. (3, m) → (m,)."""
    best = class_argmax(ensemble_probabilities)
    m = best.shape[0]
    limits = np.asarray(thresholds)[best]
    accepted = np.choose(best, ensemble_probabilities) > limits
    last = np.where(accepted, np.arange(m), -1)
    np.maximum.accumulate(last, out=last)
    intents = np.full(m, previous, dtype=np.int8)
    has = last >= 0
    intents[has] = best[last[has]]
    return intents


def oracle_labels(
    filtered: FloatArray,
    entropies: FloatArray,
    confident_entropy: float,
    unconfident_entropy: float,
) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Disagreement oracle (paper, Sec. V-A) for each tick.

    Returns the agreed label (m,) — ``NO_LABEL`` where no learner is confident or the
    confident ones disagree — and which learners are unconfident (η, m). Each unconfident
    learner receives its own features with the agreed label.
    """
    votes = class_argmax(filtered)  # (η, m)
    confident = entropies < confident_entropy
    lowest = np.where(confident, votes, N_CLASSES).min(axis=0)
    highest = np.where(confident, votes, -1).max(axis=0)
    agreed = np.where(confident.any(axis=0) & (lowest == highest), lowest, NO_LABEL)
    return agreed.astype(np.int64), entropies > unconfident_entropy
