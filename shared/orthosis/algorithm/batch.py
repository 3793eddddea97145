"""The chunked, vectorised twin of ``streaming.DeviceStream`` for offline evaluation.

A chunk of ticks is processed as whole arrays: learner probabilities, a C-implemented moving
median (bottleneck), entropies. The oracle's labels and the cumulative pool count then say
exactly at which tick the next update happens; outputs up to that tick are final. The update
changes only the learners that received samples, so only their rows of the rest of the chunk
are recomputed before the scan continues — the result is identical, tick for tick, to the
per-sample engine, with almost no work thrown away.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import bottleneck as bn
import numpy as np
from numpy.typing import NDArray

from orthosis.algorithm import linear_discriminant
from orthosis.algorithm.algorithm_config import AlgorithmConfig
from orthosis.algorithm.ensemble import (
    NO_LABEL,
    Ensemble,
    combine,
    entropy,
    learner_probabilities,
    oracle_labels,
    stack_coefficients,
    threshold_intents,
)
from orthosis.array_types import FloatArray
from orthosis.intents import (
    INITIAL_INTENT,
    INITIAL_MOTOR_COMMAND,
    N_CLASSES,
    MotorCommand,
    motor_commands,
)

CHUNK_TICKS = 4096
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


def moving_median(raw: FloatArray, window: int) -> FloatArray:
    """Trailing median over the last ``window`` samples (fewer at the start), last axis."""
    # bottleneck refuses a window longer than the data; with min_count=1 a shorter one is
    # the same filter there.
    span = min(window, raw.shape[-1])
    result: FloatArray = bn.move_median(raw, window=span, axis=-1, min_count=1)
    return result


class _Run:
    """Mutable state of one ``run_stream`` call."""

    def __init__(self, ensemble: Ensemble, config: AlgorithmConfig, columns: FloatArray) -> None:
        self.config = config
        self.columns = columns  # (d, n)
        self.window = config.median_window_samples
        self.ensemble = ensemble
        self.coefs = ensemble.coefficients(config.covariance_regularisation)
        self.stacked = stack_coefficients(self.coefs, ensemble.subsets, columns.shape[0])
        n = columns.shape[1]
        self.intents = np.empty(n, dtype=np.int8)
        self.commands = np.empty(n, dtype=np.int8)
        self.ensemble_out = np.empty((N_CLASSES, n))
        self.entropies_out = np.empty((ensemble.size, n))
        self.update_ticks: list[int] = []
        self.intent = int(INITIAL_INTENT)
        self.command = INITIAL_MOTOR_COMMAND
        self.pooled = 0
        self._empty_buffers()

    def _empty_buffers(self) -> None:
        self.buffer_ticks: list[list[NDArray[np.int64]]] = [[] for _ in range(self.ensemble.size)]
        self.buffer_labels: list[list[NDArray[np.int64]]] = [[] for _ in range(self.ensemble.size)]

    def emit(self, first: int, filtered: FloatArray, entropies: FloatArray) -> None:
        """Final outputs for ticks first .. first + m from their filtered Φ̂ (η, 3, m)."""
        combined = combine(filtered, entropies, self.config.oracle.correction_entropy)
        intents = threshold_intents(combined, self.config.thresholds.as_tuple(), self.intent)
        commands = motor_commands(intents, self.command)
        ticks = slice(first, first + intents.shape[0])
        self.intents[ticks] = intents
        self.commands[ticks] = commands
        self.ensemble_out[:, ticks] = combined
        self.entropies_out[:, ticks] = entropies
        self.intent = int(intents[-1])
        self.command = MotorCommand(int(commands[-1]))

    def scan_oracle(self, first: int, filtered: FloatArray, entropies: FloatArray) -> int:
        """Buffer the oracle's samples from tick ``first`` on; return how many ticks were
        consumed — up to and including the tick whose samples fill the pool, if any."""
        settings = self.config.oracle
        agreed, unconfident = oracle_labels(
            filtered, entropies, settings.confident_entropy, settings.unconfident_entropy
        )
        labelled = agreed != NO_LABEL
        additions = np.where(labelled, unconfident.sum(axis=0), 0)
        reached = np.flatnonzero(self.pooled + np.cumsum(additions) >= settings.pool_size)
        used = int(reached[0]) + 1 if reached.size else agreed.shape[0]
        for i in range(self.ensemble.size):
            rows = np.flatnonzero(labelled[:used] & unconfident[i, :used])
            self.buffer_ticks[i].append(rows + first)
            self.buffer_labels[i].append(agreed[rows])
        self.pooled += int(additions[:used].sum())
        return used

    def update(self, tick: int) -> list[int]:
        """Update every learner with its buffer; return the indices of learners that changed."""
        changed = []
        learners = list(self.ensemble.learners)
        coefs = list(self.coefs)
        for i, subset in enumerate(self.ensemble.subsets):
            if not any(part.size for part in self.buffer_ticks[i]):
                continue
            ticks = np.concatenate(self.buffer_ticks[i])
            samples = self.columns[np.ix_(np.asarray(subset, dtype=np.int64), ticks)].T
            labels = np.concatenate(self.buffer_labels[i])
            learners[i] = linear_discriminant.update(learners[i], samples, labels)
            coefs[i] = linear_discriminant.coefficients(
                learners[i], self.config.covariance_regularisation
            )
            changed.append(i)
        self.ensemble = Ensemble(subsets=self.ensemble.subsets, learners=tuple(learners))
        self.coefs = tuple(coefs)
        self.stacked = stack_coefficients(self.coefs, self.ensemble.subsets, self.columns.shape[0])
        self.update_ticks.append(tick)
        self.pooled = 0
        self._empty_buffers()
        return changed

    def replace(self, change: Callable[[Ensemble], Ensemble]) -> list[int]:
        """Adopt ``change(ensemble)``, the oracle's buffers kept (as ``InferenceState.adopt``
        does); every learner counts as changed."""
        self.ensemble = change(self.ensemble)
        self.coefs = self.ensemble.coefficients(self.config.covariance_regularisation)
        self.stacked = stack_coefficients(self.coefs, self.ensemble.subsets, self.columns.shape[0])
        return list(range(self.ensemble.size))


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
    """
    pending = list(ensemble_changes)
    columns = np.ascontiguousarray(np.asarray(features, dtype=np.float64).T)  # (d, n)
    n = columns.shape[1]
    run = _Run(ensemble, config, columns)
    window = run.window
    prefix = np.empty((ensemble.size, N_CLASSES, 0))  # raw Φ of the previous window-1 ticks
    start = 0
    while start < n:
        stop = min(n, start + chunk_ticks)
        if pending:
            # A chunk ends at the next outside change, so a change never recomputes ticks.
            stop = min(stop, max(start + 1, pending[0][0] + 1))
        raw = learner_probabilities(run.stacked, columns[:, start:stop])
        history = np.concatenate([prefix, raw], axis=2)  # raw Φ as the per-sample engine saw it
        offset = prefix.shape[2]
        filtered = moving_median(history, window)[:, :, offset:]
        entropies = entropy(filtered)
        position = 0
        length = stop - start
        while position < length:
            limit = length
            if pending and pending[0][0] < stop:
                limit = max(position + 1, pending[0][0] - start + 1)
            rest = slice(position, limit)
            used = (
                run.scan_oracle(start + position, filtered[:, :, rest], entropies[:, rest])
                if config.adapt
                else limit - position
            )
            done = slice(position, position + used)
            run.emit(start + position, filtered[:, :, done], entropies[:, done])
            position += used
            changed: list[int] = []
            if config.adapt and run.pooled >= config.oracle.pool_size:
                changed = run.update(start + position - 1)
            while pending and pending[0][0] <= start + position - 1:
                changed = run.replace(pending.pop(0)[1])
            if changed and position < length:
                _recompute(run, changed, history, offset, position, start, stop)
                filtered[changed, :, position:] = _recomputed_median(
                    history[changed], offset + position, window
                )
                entropies[changed, position:] = entropy(filtered[changed, :, position:])
        prefix = history[:, :, max(0, history.shape[2] - (window - 1)) :]
        start = stop
    return StreamResult(
        intents=run.intents,
        commands=run.commands,
        ensemble=run.ensemble_out,
        entropies=run.entropies_out,
        update_ticks=tuple(run.update_ticks),
        final_ensemble=run.ensemble,
    )


def _recompute(
    run: _Run,
    changed: list[int],
    history: FloatArray,
    offset: int,
    position: int,
    start: int,
    stop: int,
) -> None:
    """Overwrite the changed learners' raw Φ for the rest of the chunk with the new model's."""
    history[changed, :, offset + position :] = learner_probabilities(
        run.stacked.rows(changed), run.columns[:, start + position : stop]
    )


def _recomputed_median(rows: FloatArray, first: int, window: int) -> FloatArray:
    """Moving median of ``rows`` (k, 3, t) from index ``first`` on, with its trailing window."""
    low = max(0, first - (window - 1))
    segment = rows[:, :, low:]
    # A window cut at the start of the stream (low == 0 with fewer samples) is the same
    # min_count=1 filter the whole-array call computes there.
    return moving_median(segment, window)[:, :, first - low :]
