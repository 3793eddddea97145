"""The chunked, vectorised twin of ``streaming.DeviceStream`` for offline evaluation.

It processes runs of ticks between oracle updates as whole arrays: learner probabilities, a
C-implemented moving median (bottleneck), entropies, the oracle's labels, and the cumulative
pool count, which tells exactly at which tick the next update happens. The chunk is cut
there, the learners are updated, and processing resumes on the next tick — so the result is
identical, tick for tick, to the per-sample engine.
"""

from __future__ import annotations

from dataclasses import dataclass

import bottleneck as bn
import numpy as np
from numpy.typing import NDArray

from orthosis.algorithm_config import AlgorithmConfig
from orthosis.ensemble import (
    NO_LABEL,
    Ensemble,
    combine,
    entropy,
    learner_probabilities,
    oracle_labels,
    threshold_intents,
)
from orthosis.intents import INITIAL_INTENT, INITIAL_MOTOR_COMMAND, N_CLASSES, motor_commands
from orthosis.linear_discriminant import update

Array = NDArray[np.float64]

_MIN_CHUNK = 64
_MAX_CHUNK = 8192


@dataclass(frozen=True)
class StreamResult:
    """Per-tick outputs of a whole stream: ``intents``/``commands`` (n,), ``ensemble`` (3, n),
    ``entropies`` (η, n); ``update_ticks`` lists the ticks after which an oracle update ran."""

    intents: NDArray[np.int8]
    commands: NDArray[np.int8]
    ensemble: Array
    entropies: Array
    update_ticks: tuple[int, ...]
    final_ensemble: Ensemble

    @property
    def oracle_updates(self) -> int:
        return len(self.update_ticks)


def run_stream(ensemble: Ensemble, config: AlgorithmConfig, features: Array) -> StreamResult:
    """Run the method over standardised ``features`` (n, d) from the initial stream state."""
    columns = np.ascontiguousarray(np.asarray(features, dtype=np.float64).T)  # (d, n)
    n = columns.shape[1]
    window = config.median_window_samples
    eta = ensemble.size
    coefs = ensemble.coefficients(config.covariance_regularisation)
    settings = config.oracle
    thresholds = config.thresholds.as_tuple()

    intents = np.empty(n, dtype=np.int8)
    commands = np.empty(n, dtype=np.int8)
    ensemble_out = np.empty((N_CLASSES, n))
    entropies_out = np.empty((eta, n))
    update_ticks: list[int] = []
    buffer_ticks: list[list[NDArray[np.int64]]] = [[] for _ in range(eta)]
    buffer_labels: list[list[NDArray[np.int64]]] = [[] for _ in range(eta)]

    prefix = np.empty((eta, N_CLASSES, 0))  # raw Φ of the previous window-1 ticks
    previous_intent = int(INITIAL_INTENT)
    previous_command = INITIAL_MOTOR_COMMAND
    pooled = 0
    chunk = 1024
    start = 0
    while start < n:
        stop = min(n, start + chunk)
        raw = learner_probabilities(coefs, ensemble.subsets, columns[:, start:stop])
        joined = np.concatenate([prefix, raw], axis=2)
        # bottleneck refuses a window longer than the data; with min_count=1 a shorter one is
        # the same filter there.
        span = min(window, joined.shape[2])
        filtered = bn.move_median(joined, window=span, axis=2, min_count=1)[:, :, prefix.shape[2] :]
        entropies = entropy(filtered)
        hit = -1
        if config.adapt:
            agreed, unconfident = oracle_labels(
                filtered, entropies, settings.confident_entropy, settings.unconfident_entropy
            )
            additions = np.where(agreed != NO_LABEL, unconfident.sum(axis=0), 0)
            reached = np.flatnonzero(pooled + np.cumsum(additions) >= settings.pool_size)
            if reached.size:
                hit = int(reached[0])
        used = hit + 1 if hit >= 0 else stop - start
        filtered = filtered[:, :, :used]
        entropies = entropies[:, :used]
        combined = combine(filtered, entropies, settings.correction_entropy)
        chunk_intents = threshold_intents(combined, thresholds, previous_intent)
        chunk_commands = motor_commands(chunk_intents, previous_command)
        ticks = slice(start, start + used)
        intents[ticks] = chunk_intents
        commands[ticks] = chunk_commands
        ensemble_out[:, ticks] = combined
        entropies_out[:, ticks] = entropies
        previous_intent = int(chunk_intents[-1])
        previous_command = type(previous_command)(int(chunk_commands[-1]))

        if config.adapt:
            labelled = agreed[:used] != NO_LABEL
            for i in range(eta):
                rows = np.flatnonzero(labelled & unconfident[i, :used])
                buffer_ticks[i].append(rows + start)
                buffer_labels[i].append(agreed[rows])
            pooled += int(additions[:used].sum())
            if hit >= 0:
                ensemble = _flush(ensemble, columns, buffer_ticks, buffer_labels)
                coefs = ensemble.coefficients(config.covariance_regularisation)
                update_ticks.append(start + hit)
                buffer_ticks = [[] for _ in range(eta)]
                buffer_labels = [[] for _ in range(eta)]
                pooled = 0
                # Updates tend to come at a steady rate: size the next chunk to about two
                # update intervals so little work past the next update is thrown away.
                chunk = int(np.clip(2 * used, _MIN_CHUNK, _MAX_CHUNK))
            else:
                chunk = min(2 * chunk, _MAX_CHUNK)
        else:
            chunk = _MAX_CHUNK
        seen = np.concatenate([prefix, raw[:, :, :used]], axis=2)
        prefix = seen[:, :, max(0, seen.shape[2] - (window - 1)) :]
        start += used

    return StreamResult(
        intents=intents,
        commands=commands,
        ensemble=ensemble_out,
        entropies=entropies_out,
        update_ticks=tuple(update_ticks),
        final_ensemble=ensemble,
    )


def _flush(
    ensemble: Ensemble,
    columns: Array,
    buffer_ticks: list[list[NDArray[np.int64]]],
    buffer_labels: list[list[NDArray[np.int64]]],
) -> Ensemble:
    learners = []
    for i, (learner, subset) in enumerate(zip(ensemble.learners, ensemble.subsets, strict=True)):
        ticks = np.concatenate(buffer_ticks[i]) if buffer_ticks[i] else np.empty(0, np.int64)
        if ticks.size == 0:
            learners.append(learner)
            continue
        samples = columns[np.ix_(np.asarray(subset, dtype=np.int64), ticks)].T
        learners.append(update(learner, samples, np.concatenate(buffer_labels[i])))
    return Ensemble(subsets=ensemble.subsets, learners=tuple(learners))
