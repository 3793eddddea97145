"""The chunked, compiled twin of ``streaming.DeviceStream`` for offline evaluation.

A chunk of ticks goes through the learners, the moving median and the entropies as whole
arrays (``batch_kernels``); one compiled scan then votes tick by tick and pools the oracle's
labels up to the tick that fills the pool. The update changes only the learners that received
samples, so only their rows are recomputed — over a short horizon first, doubling while no
update comes, so that little work is thrown away at the next one. The result is identical,
tick for tick, to the per-sample engine.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from orthosis.algorithm import linear_discriminant
from orthosis.algorithm.algorithm_config import AlgorithmConfig
from orthosis.algorithm.ensemble import Ensemble, stack_coefficients
from orthosis.array_types import FloatArray
from orthosis.errors import InvalidInputError
from orthosis.intents import INITIAL_INTENT, INITIAL_MOTOR_COMMAND, N_CLASSES
from orthosis.kernels import batch_kernels

CHUNK_TICKS = 4096
# Ticks computed ahead of the scan, at the start of a chunk and right after an update (for
# the changed learners); the horizon doubles each time the scan reaches it without an
# update. Work past the next update is thrown away for the learners it changes.
CHUNK_HORIZON = 1024
UPDATE_HORIZON = 256
# A change of the ensemble decided outside the oracle (tracking-dssm's class means): after
# tick ``[0]`` the ensemble becomes ``[1](ensemble)``, after any oracle update at that tick.
EnsembleChange = tuple[int, Callable[[Ensemble], Ensemble]]


@dataclass(frozen=True)
class StreamResult:
    """Per-tick outputs of a whole stream: ``intents``/``commands`` (n,), ``ensemble`` (3, n),
    ``entropies`` (η, n); ``update_ticks`` lists the ticks after which an oracle update ran."""

    intents: NDArray[np.int8]
    commands: NDArray[np.int8]
    ensemble: FloatArray
    entropies: FloatArray
    update_ticks: tuple[int, ...]
    final_ensemble: Ensemble

    @property
    def oracle_updates(self) -> int:
        return len(self.update_ticks)


class _Run:
    """Mutable state of one ``run_stream`` call: the learners in force, the chunk's work
    arrays, the oracle's pool and the outputs."""

    def __init__(
        self, ensemble: Ensemble, config: AlgorithmConfig, columns: FloatArray, chunk: int
    ) -> None:
        eta = ensemble.size
        settings = config.oracle
        self.config = config
        self.columns = columns  # (d, n)
        self.span = config.median_window_samples
        self.prefix = self.span - 1  # raw Φ of the ticks before the chunk, for the median
        self.ensemble = ensemble
        self._adopt_all(ensemble)
        self.history = np.zeros((eta, N_CLASSES, self.prefix + chunk))  # raw Φ
        self.filtered = np.empty((eta, N_CLASSES, chunk))
        self.entropies = np.empty((eta, chunk))
        self.best = np.empty((eta, chunk), dtype=np.int8)
        self.exponentials = np.empty((N_CLASSES - 1, eta * chunk))  # the two non-top classes
        self.logarithms = np.empty((N_CLASSES, eta * chunk))
        self.base = self.prefix  # first history index that holds a tick of the stream
        # Each series' sorted median window, kept between ranges (batch_kernels).
        self.windows = np.empty((eta, N_CLASSES, 2, self.span + 2))
        self.window_ticks = np.full(eta, -1, dtype=np.int64)
        # The pool never exceeds pool_size − 1 before the tick that fills it adds ≤ η.
        capacity = settings.pool_size + eta + 1  # + 1: the scan writes before it counts
        self.pool_ticks = np.empty((eta, capacity), dtype=np.int64)
        self.pool_labels = np.empty((eta, capacity), dtype=np.int64)
        self.pool_counts = np.zeros(eta, dtype=np.int64)
        self.state = np.array([int(INITIAL_INTENT), int(INITIAL_MOTOR_COMMAND), 0], np.int64)
        self.settings = np.array(
            [
                settings.correction_entropy,
                settings.confident_entropy,
                settings.unconfident_entropy,
                settings.pool_size,
            ]
        )
        self.thresholds = np.array(config.thresholds.as_tuple())
        self.lo = np.zeros(eta, dtype=np.int64)  # the ranges ``compute`` works on
        self.hi = np.zeros(eta, dtype=np.int64)
        self.offsets = np.zeros(eta, dtype=np.int64)
        self.subset_rows = [
            np.asarray(subset, dtype=np.int64)[:, None] for subset in ensemble.subsets
        ]
        n = columns.shape[1]
        self.intents = np.empty(n, dtype=np.int8)
        self.commands = np.empty(n, dtype=np.int8)
        self.ensemble_out = np.empty((N_CLASSES, n))
        self.entropies_out = np.empty((eta, n))
        self.update_ticks: list[int] = []

    def _adopt_all(self, ensemble: Ensemble) -> None:
        self.ensemble = ensemble
        self.coefs = list(ensemble.coefficients(self.config.covariance_regularisation))
        stacked = stack_coefficients(self.coefs, ensemble.subsets, self.columns.shape[0])
        self.weights = stacked.weights  # (η, 3, d), owned by this run
        self.intercepts = np.ascontiguousarray(stacked.intercepts[:, :, 0])  # (η, 3)
        self.used = stacked.used

    def compute(self, start: int, size: int) -> None:
        """Raw Φ, filtered Φ̂ and entropies of learner i for chunk ticks lo[i] .. hi[i]
        (``plan_ranges``), ``size`` learner ticks in all."""
        lo, hi, offsets = self.lo, self.hi, self.offsets
        batch_kernels.shifted_scores(
            self.weights, self.intercepts, self.used, self.columns, start, lo, hi, offsets,
            self.exponentials, self.best,
        )  # fmt: skip
        values = self.exponentials[:, :size]
        np.exp(values, out=values)
        batch_kernels.normalise_and_filter(
            self.exponentials, self.best, lo, hi, offsets, self.history, self.base,
            self.prefix, self.span, start, self.windows, self.window_ticks, self.filtered,
            self.logarithms,
        )  # fmt: skip
        values = self.logarithms[:, :size]
        np.log(values, out=values)
        batch_kernels.fill_entropies(
            self.filtered, self.logarithms, lo, hi, offsets, self.entropies
        )

    def scan(self, start: int, position: int, limit: int) -> int:
        """Outputs and oracle labels of chunk ticks position .. limit; returns ticks consumed."""
        return int(
            batch_kernels.scan_ticks(
                self.filtered, self.entropies, position, limit, start, self.settings,
                self.thresholds, self.config.adapt, self.state, self.pool_ticks,
                self.pool_labels, self.pool_counts, self.intents, self.commands,
                self.ensemble_out, self.entropies_out,
            )
        )  # fmt: skip

    @property
    def pool_full(self) -> bool:
        return self.config.adapt and self.state[2] >= self.config.oracle.pool_size

    def update(self, tick: int) -> list[int]:
        """Update every learner with its pooled samples; return the learners that changed."""
        changed = []
        learners = list(self.ensemble.learners)
        for i, subset in enumerate(self.ensemble.subsets):
            count = int(self.pool_counts[i])
            if not count:
                continue
            ticks = self.pool_ticks[i, :count]
            samples = self.columns[self.subset_rows[i], ticks].T  # as np.ix_ would index
            labels = self.pool_labels[i, :count].copy()
            learners[i] = linear_discriminant.update(learners[i], samples, labels)
            coef = linear_discriminant.coefficients(
                learners[i], self.config.covariance_regularisation
            )
            self.coefs[i] = coef
            # As stack_coefficients builds the row.
            self.weights[i] = 0.0
            self.weights[i][:, list(subset)] = coef.weights.T
            self.intercepts[i] = coef.intercepts
            changed.append(i)
        self.used = np.flatnonzero(self.weights.any(axis=(0, 1)))
        self.ensemble = Ensemble(subsets=self.ensemble.subsets, learners=tuple(learners))
        self.update_ticks.append(tick)
        self.pool_counts[:] = 0
        self.state[2] = 0
        return changed

    def replace(self, change: Callable[[Ensemble], Ensemble]) -> list[int]:
        """Adopt ``change(ensemble)``, the oracle's pool kept (as ``InferenceState.adopt``
        does); every learner counts as changed."""
        self._adopt_all(change(self.ensemble))
        return list(range(self.ensemble.size))

    def run_chunk(self, start: int, stop: int, pending: list[EnsembleChange]) -> None:
        """Ticks start .. stop, final; ``pending`` outside changes are applied and removed."""
        length = stop - start
        self.base = self.prefix - min(self.prefix, start)
        # Chunk ticks of learner i below fresh[i] are computed with the learner in force.
        fresh = np.zeros(self.ensemble.size, dtype=np.int64)
        position = 0
        horizon = CHUNK_HORIZON
        while position < length:
            limit = length
            if pending and pending[0][0] < stop:
                # Nothing past the next outside change is computed: it would be redone.
                limit = max(position + 1, pending[0][0] - start + 1)
            size, ready = batch_kernels.plan_ranges(
                fresh, min(limit, position + horizon), self.lo, self.hi, self.offsets
            )
            if size:
                self.compute(start, size)
            position += self.scan(start, position, min(limit, ready))
            horizon *= 2
            changed: list[int] = []
            if self.pool_full:
                changed = self.update(start + position - 1)
            while pending and pending[0][0] <= start + position - 1:
                changed = self.replace(pending.pop(0)[1])
            if changed:
                fresh[changed] = position
                horizon = UPDATE_HORIZON
        # The next chunk's median reads the last window − 1 raw Φ of this one.
        self.history[:, :, : self.prefix] = self.history[:, :, length : length + self.prefix]


def run_stream(
    ensemble: Ensemble,
    config: AlgorithmConfig,
    features: FloatArray,
    *,
    chunk_ticks: int = CHUNK_TICKS,
    ensemble_changes: Sequence[EnsembleChange] = (),
) -> StreamResult:
    """Run the method over standardised ``features`` (n, d) from the initial stream state.

    ``chunk_ticks`` changes only speed and memory, never the result (tests vary it).
    ``ensemble_changes`` (in tick order) apply as the per-sample engine applies them.
    Features are finite (the standardiser's input is validated); a NaN would still give the
    per-sample engine's result, as the median is ``np.median``'s, NaN included.
    """
    if chunk_ticks < 1:
        raise InvalidInputError(f"chunk_ticks must be at least 1, got {chunk_ticks}")
    pending = list(ensemble_changes)
    columns = np.ascontiguousarray(np.asarray(features, dtype=np.float64).T)  # (d, n)
    n = columns.shape[1]
    run = _Run(ensemble, config, columns, max(1, min(chunk_ticks, n)))
    for start in range(0, n, chunk_ticks):
        run.run_chunk(start, min(n, start + chunk_ticks), pending)
    return StreamResult(
        intents=run.intents,
        commands=run.commands,
        ensemble=run.ensemble_out,
        entropies=run.entropies_out,
        update_ticks=tuple(run.update_ticks),
        final_ensemble=run.ensemble,
    )
