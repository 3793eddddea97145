"""Motor-command accuracy (paper, Sec. VII) and the one-sided rank-sum test of Table II."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from orthosis.intents import motor_commands


def motor_command_accuracy(
    predicted_commands: NDArray[np.integer], true_intents: NDArray[np.integer]
) -> float:
    """Share of ticks where the predicted command equals the command the true intents give."""
    truth = motor_commands(true_intents)
    if truth.shape != np.shape(predicted_commands) or truth.size == 0:
        raise ValueError(
            f"need equal, non-empty streams, got {np.shape(predicted_commands)} and {truth.shape}"
        )
    return float(np.mean(np.asarray(predicted_commands) == truth))


def rank_sum_greater(ours: Sequence[float], theirs: Sequence[float]) -> float:
    """One-sided Wilcoxon rank-sum (Mann-Whitney U) p-value for 'ours tends to be greater'.

    scipy's exact distribution is used for small samples without ties, the normal
    approximation otherwise; NaN when either side is empty or all values are equal.
    """
    if not ours or not theirs:
        return float("nan")
    if len(set(ours) | set(theirs)) == 1:
        return float("nan")
    return float(stats.mannwhitneyu(ours, theirs, alternative="greater").pvalue)


def signed_rank_greater(ours: Sequence[float], theirs: Sequence[float]) -> float:
    """One-sided Wilcoxon signed-rank p-value for 'ours is greater' on paired results (the
    same test recordings); zero differences are dropped. NaN when no pair differs."""
    if len(ours) != len(theirs):
        raise ValueError(f"paired test needs equal lengths, got {len(ours)} and {len(theirs)}")
    differences = np.asarray(ours, dtype=np.float64) - np.asarray(theirs, dtype=np.float64)
    if not np.any(differences != 0.0):
        return float("nan")
    return float(stats.wilcoxon(differences, alternative="greater", zero_method="wilcox").pvalue)


def json_p_value(p: float) -> float | None:
    """``p`` for a JSON document, which has no NaN: None where the test was undefined."""
    return None if math.isnan(p) else p
