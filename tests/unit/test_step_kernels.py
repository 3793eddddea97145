"""A live tick (``InferenceState.step``, compiled) against the numpy kernels of ``ensemble``
on one column, bit for bit: the reference here is those kernels composed as the step ran them
before it was compiled."""

from __future__ import annotations

import numpy as np
import pytest

from orthosis.algorithm.algorithm_config import AlgorithmConfig
from orthosis.algorithm.ensemble import (
    Ensemble,
    combine,
    entropy,
    learner_probabilities,
    threshold_intents,
)
from orthosis.algorithm.streaming import InferenceState, trailing_median
from orthosis.intents import INITIAL_INTENT, N_CLASSES

from .stream_fixtures import subject_and_ensemble


class NumpyStep:
    """The per-sample step as numpy kernels: ring of raw Φ, trailing median, entropies,
    corrected ensemble, thresholds with hold-previous."""

    def __init__(self, ensemble: Ensemble, config: AlgorithmConfig) -> None:
        self.window = config.median_window_samples
        self.history = np.zeros((ensemble.size, N_CLASSES, self.window))
        self.filled = self.position = 0
        self.intent = int(INITIAL_INTENT)
        self.stacked = ensemble.stacked(config.covariance_regularisation)

    def step(
        self, features: np.ndarray, config: AlgorithmConfig
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        raw = learner_probabilities(self.stacked, features[:, None])
        self.history[:, :, self.position] = raw[:, :, 0]
        self.position = (self.position + 1) % self.window
        self.filled = min(self.filled + 1, self.window)
        filtered = trailing_median(self.history[:, :, : self.filled])[:, :, None]
        entropies = entropy(filtered)
        ensemble = combine(filtered, entropies, config.oracle.correction_entropy)
        thresholds = config.thresholds.as_tuple()
        self.intent = int(threshold_intents(ensemble, thresholds, self.intent)[0])
        return filtered[:, :, 0], entropies[:, 0], ensemble[:, 0], self.intent


def assert_same_ticks(ensemble: Ensemble, config: AlgorithmConfig, features: np.ndarray) -> None:
    compiled, reference = InferenceState(ensemble, config), NumpyStep(ensemble, config)
    for tick, x in enumerate(features):
        got = compiled.step(x, config)
        with np.errstate(invalid="ignore", over="ignore"):  # inf · 0 of the NaN/inf ticks
            filtered, entropies, combined, intent = reference.step(x, config)
        where = f"tick {tick}"
        np.testing.assert_array_equal(got.filtered, filtered, err_msg=where)
        np.testing.assert_array_equal(got.entropies, entropies, err_msg=where)
        np.testing.assert_array_equal(got.ensemble, combined, err_msg=where)
        assert int(got.intent) == intent, where
    np.testing.assert_array_equal(compiled.history, reference.history)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_drifting_stream_gives_the_numpy_kernels_bits(seed: int) -> None:
    rng = np.random.default_rng(seed)
    subject, ensemble = subject_and_ensemble(rng)
    features, _ = subject.stream(rng, 700, drift_scale=1.5)
    # Thresholds that hold intents now and then, and a correction that sometimes selects none.
    config = AlgorithmConfig().model_copy(
        update={"thresholds": AlgorithmConfig().thresholds.model_copy(update={"open": 0.7})}
    )
    assert_same_ticks(ensemble, config, features)


def test_extreme_scores_nan_and_an_even_window_give_the_numpy_kernels_bits() -> None:
    rng = np.random.default_rng(7)
    subject, ensemble = subject_and_ensemble(rng)
    features, _ = subject.stream(rng, 120)
    features[10] *= 1e3  # probabilities of exactly 0 and 1: log's zero branch
    features[40, :] = np.nan  # a NaN tick poisons the window that holds it
    features[90, 0] = np.inf
    even = AlgorithmConfig(median_window_s=0.05)  # 6 samples: the mean of the middle two
    assert even.median_window_samples % 2 == 0
    assert_same_ticks(ensemble, even, features)
    assert_same_ticks(ensemble, AlgorithmConfig(), features)
