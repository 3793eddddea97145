"""Synthetic, seeded feature streams with drift, shared by the engine tests and benchmarks."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from orthosis.algorithm.ensemble import Ensemble, Subsets, fit_ensemble, random_subsets


@dataclass(frozen=True)
class SyntheticSubject:
    """Class centres (3, d) over three kinds of feature: stable ones; ``fading`` ones whose
    class separation shrinks over a stream (electrodes losing contact); ``weak`` ones that
    barely separate the classes at all (a poorly placed electrode)."""

    centres: NDArray[np.float64]
    fading: NDArray[np.bool_]
    weak: NDArray[np.bool_]

    @classmethod
    def draw(cls, rng: np.random.Generator, n_features: int = 11) -> SyntheticSubject:
        kind = rng.permutation(np.arange(n_features) % 3)
        centres = rng.normal(0.0, 1.5, size=(3, n_features))
        centres[:, kind == 2] *= 0.1
        return cls(centres=centres, fading=kind == 1, weak=kind == 2)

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

    def views(self) -> Subsets:
        """One subset per kind of feature: learners that stay confident, lose confidence, or
        are never confident — so the oracle has work to do."""
        groups = (~(self.fading | self.weak), self.fading, self.weak)
        return tuple(tuple(int(i) for i in np.flatnonzero(g)) for g in groups if g.any())


def subject_and_ensemble(
    rng: np.random.Generator, n_features: int = 11, random_learners: tuple[int, int] = (3, 6)
) -> tuple[SyntheticSubject, Ensemble]:
    """A subject and an ensemble trained on its undrifted data: random subsets plus the
    subject's three views."""
    subject = SyntheticSubject.draw(rng, n_features)
    features, labels = subject.stream(rng, 600, drift_scale=0.0)
    subsets = (*random_subsets(n_features, rng, ensemble_sizes=random_learners), *subject.views())
    return subject, fit_ensemble(features, labels, subsets)
