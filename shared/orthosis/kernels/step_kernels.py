"""Compiled loops of one live tick (``InferenceState.step``), bit-identical to the numpy
kernels of ``ensemble`` and ``streaming.trailing_median`` on one column.

Why: a live tick works on (η, 3) arrays, where each of the numpy kernels' twenty-odd calls
costs more in dispatch than in arithmetic (about 100 µs a tick, the largest item of live
inference). As in ``batch_kernels``, only exact operations run compiled, in numpy's order;
``exp`` and ``log`` stay numpy's own calls between the kernels, so a tick is: ``scores``,
numpy's exp, ``filter_tick``, numpy's log, ``decide_tick``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from orthosis.array_types import FloatArray
from orthosis.intents import N_CLASSES
from orthosis.kernels.batch_kernels import compiled

_LN3 = math.log(3.0)


@compiled
def shifted_scores(
    weights: FloatArray,
    intercepts: FloatArray,
    used: NDArray[np.int64],
    features: FloatArray,
    shifted: FloatArray,
) -> None:
    """``ensemble.learner_probabilities`` up to its exp, one tick: sₖ − maxₖ sₖ of every
    learner into ``shifted`` (η, 3); the sums run feature by feature, as numpy's do."""
    for i in range(weights.shape[0]):
        s0 = intercepts[i, 0, 0]
        s1 = intercepts[i, 1, 0]
        s2 = intercepts[i, 2, 0]
        for j in used:
            x = features[j]
            s0 = s0 + weights[i, 0, j] * x
            s1 = s1 + weights[i, 1, j] * x
            s2 = s2 + weights[i, 2, j] * x
        top = s0 if (s0 >= s1 or math.isnan(s0)) else s1  # np.maximum: NaN wins
        top = top if (top >= s2 or math.isnan(top)) else s2
        shifted[i, 0] = s0 - top
        shifted[i, 1] = s1 - top
        shifted[i, 2] = s2 - top


@compiled
def filter_tick(
    exponentials: FloatArray,
    history: FloatArray,
    position: int,
    filled: int,
    window: FloatArray,
    filtered: FloatArray,
    log_arguments: FloatArray,
) -> None:
    """Raw Φ = exp / Σ exp into ``history[:, :, position]``; the median of each series' first
    ``filled`` values into ``filtered`` (η, 3), as ``trailing_median``: the middle of the
    sorted values or (a + b) / 2 of the middle two, NaN if one is NaN; and for the entropy the
    filtered values into ``log_arguments``, 1 (log 1 = 0) where one is not > 0."""
    half = filled // 2
    for i in range(history.shape[0]):
        total = exponentials[i, 0] + exponentials[i, 1] + exponentials[i, 2]
        for k in range(N_CLASSES):
            history[i, k, position] = exponentials[i, k] / total
        for k in range(N_CLASSES):
            nan = False
            for t in range(filled):  # insertion sort: 26 values, no allocation
                value = history[i, k, t]
                nan |= math.isnan(value)
                j = t
                while j > 0 and window[j - 1] > value:
                    window[j] = window[j - 1]
                    j -= 1
                window[j] = value
            if nan:
                median = math.nan
            else:
                odd = filled % 2
                median = window[half] if odd else (window[half - 1] + window[half]) / 2
            filtered[i, k] = median
            log_arguments[i, k] = median if median > 0 else 1.0


@compiled
def decide_tick(
    filtered: FloatArray,
    logarithms: FloatArray,
    correction_entropy: float,
    thresholds: FloatArray,
    previous: int,
    entropies: FloatArray,
    ensemble: FloatArray,
) -> int:
    """Entropies (``ensemble.entropy``), the corrected ensemble Φ̄ (``ensemble.combine``) and
    the intent with hold-previous (``ensemble.threshold_intents``) of one tick."""
    eta = filtered.shape[0]
    selected = 0
    for i in range(eta):
        total = logarithms[i, 0] * filtered[i, 0]
        total = total + logarithms[i, 1] * filtered[i, 1]
        total = total + logarithms[i, 2] * filtered[i, 2]
        entropies[i] = -total / _LN3
        selected += entropies[i] < correction_entropy
    p = np.zeros(N_CLASSES)
    for i in range(eta):
        take = (selected == 0) | (entropies[i] < correction_entropy)
        for k in range(N_CLASSES):
            p[k] = p[k] + (filtered[i, k] if take else 0.0)
    for k in range(N_CLASSES):
        ensemble[k] = p[k] / eta
    p0, p1, p2 = ensemble[0], ensemble[1], ensemble[2]
    best = 0 if (p0 >= p1) & (p0 >= p2) else (1 if p1 >= p2 else 2)
    return best if ensemble[best] > thresholds[best] else previous


def warm_up() -> None:
    """Load (or compile) the kernels now, with the argument types a tick passes: the first
    call of each costs about half a second from numba's cache here (seconds without one), which
    a service pays at start-up rather than at its first tick — where a lockstep replay's
    inference took it for a late oracle and the bridge for a stale intent."""
    eta, n_features, window = 1, 1, 2
    weights, intercepts = np.zeros((eta, N_CLASSES, n_features)), np.zeros((eta, N_CLASSES, 1))
    scores, filtered, logarithms = (np.ones((eta, N_CLASSES)) for _ in range(3))
    shifted_scores(weights, intercepts, np.arange(n_features), np.zeros(n_features), scores)
    np.exp(scores, out=scores)
    history = np.zeros((eta, N_CLASSES, window))
    filter_tick(scores, history, 0, 1, np.empty(window), filtered, logarithms)
    decide_tick(filtered, logarithms, 0.5, np.zeros(N_CLASSES), 0, np.empty(eta), np.empty(3))
