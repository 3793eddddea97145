"""Synthetic, seeded feature streams with drift, shared by the engine tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from orthosis.ensemble import Ensemble, fit_ensemble, random_subsets


@dataclass(frozen=True)
class SyntheticSubject:
    """Class centres (3, d); on the ``fading`` features (d,) class separation fades over a
    stream, as when electrodes lose contact."""

    centres: NDArray[np.float64]
    fading: NDArray[np.bool_]

    @classmethod
    def draw(cls, rng: np.random.Generator, n_features: int = 11) -> SyntheticSubject:
        centres = rng.normal(0.0, 1.5, size=(3, n_features))
        # Half the features lose their class information: learners built on them lose
        # confidence while the others stay confident, the situation the oracle is made for.
        return cls(centres=centres, fading=rng.random(n_features) < 0.5)

    def stream(
        self, rng: np.random.Generator, n: int, drift_scale: float = 1.0
    ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """Features (n, d) and labels (n,) in holds of 50-300 ticks; separation on the fading
        features shrinks linearly to zero at ``drift_scale`` 1."""
        labels = np.empty(n, dtype=np.int64)
        position = 0
        while position < n:
            length = int(rng.integers(50, 300))
            labels[position : position + length] = rng.integers(0, 3)
            position += length
        progress = np.linspace(0.0, 1.0, n)[:, None] * drift_scale
        separation = 1.0 - progress * self.fading
        noise = rng.normal(0.0, 1.0, size=(n, self.centres.shape[1]))
        return self.centres[labels] * separation + noise, labels


def subject_and_ensemble(
    rng: np.random.Generator, n_features: int = 11
) -> tuple[SyntheticSubject, Ensemble]:
    """A subject and an ensemble trained on its undrifted data: random subsets, plus learners
    that see only fading features (they become unconfident) or only stable ones."""
    subject = SyntheticSubject.draw(rng, n_features)
    features, labels = subject.stream(rng, 600, drift_scale=0.0)
    fading = tuple(int(i) for i in np.flatnonzero(subject.fading)) or (0,)
    stable = tuple(int(i) for i in np.flatnonzero(~subject.fading)) or (0,)
    subsets = (*random_subsets(n_features, rng, ensemble_sizes=(3, 6)), fading, stable)
    return subject, fit_ensemble(features, labels, subsets)
