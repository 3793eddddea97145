"""Offline evaluation of methods on recordings: train, run the batch engine, score, compare."""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from orthosis.algorithm.algorithm_config import AlgorithmConfig, Thresholds
from orthosis.algorithm.armband_alignment import Realignment, align_stream
from orthosis.algorithm.batch import StreamResult, run_stream
from orthosis.algorithm.class_tracking import MeanUpdate, shift_learner_means, track_stream
from orthosis.algorithm.methods import METHODS, OUR_METHODS, train
from orthosis.algorithm.streaming import DeviceStream
from orthosis.array_types import FloatArray
from orthosis.datasets.recording_source import load_source
from orthosis.errors import InvalidInputError
from orthosis.model.model_file import Method, Model
from orthosis.recording import Recording
from orthosis.studies.metrics import motor_command_accuracy, rank_sum_greater

REFERENCE_METHOD: Method = "dssm-partial"


@dataclass(frozen=True)
class EvaluationRow:
    method: Method
    recording: str
    motor_command_accuracy: float
    oracle_updates: int
    ticks: int
    realignments: tuple[Realignment, ...] = ()


def load_recording(source: str | Path) -> Recording:
    """Read a recording source: a lab CSV, a MyoDisCo or a Côté-Allard session folder, with
    optional ``#reps=`` / ``#cycles=`` / ``#seconds=`` selectors (``SOURCE_HELP``)."""
    return load_source(source)


def select_model_columns(model: Model, recording: Recording) -> Recording:
    """Select the model's features from a recording; name any that the recording lacks."""
    missing = [name for name in model.feature_names if name not in recording.feature_names]
    if missing:
        raise InvalidInputError(
            f"recording {recording.name!r} lacks features {missing} that the model needs "
            f"(it has {list(recording.feature_names)})"
        )
    columns = [recording.feature_names.index(name) for name in model.feature_names]
    return Recording(
        name=recording.name,
        tick_time_ns=recording.tick_time_ns,
        features=recording.features[:, columns],
        feature_names=model.feature_names,
        labels=recording.labels,
    )


def run_model(
    model: Model, recording: Recording, thresholds: Thresholds | None = None
) -> StreamResult:
    return run_model_aligned(model, recording, thresholds)[0]


def run_model_aligned(
    model: Model, recording: Recording, thresholds: Thresholds | None = None
) -> tuple[StreamResult, tuple[Realignment, ...]]:
    """``run_model`` plus the armband re-alignments aligned-dssm made (none for the others).

    The re-alignment reads only the features, never the ensemble's outputs, so the shift
    schedule is decided first, causally, and the ensemble then runs on the aligned stream —
    exactly what the per-tick engine does tick by tick."""
    selected = select_model_columns(model, recording)
    config = model.document.algorithm
    if thresholds is not None:
        config = config.model_copy(update={"thresholds": thresholds})
    features = model.standardiser.transform(selected.features)
    if model.document.tracking is not None:
        result, realignments, _ = run_tracked(model, features, config)
        return result, realignments
    alignment = model.alignment
    document = model.document.alignment
    if alignment is None or document is None:
        return run_stream(model.ensemble, config, features), ()
    stream = align_stream(alignment, document.settings, features, document.shift)
    return run_stream(model.ensemble, config, stream.features), stream.realignments


def run_tracked(
    model: Model, features: FloatArray, config: AlgorithmConfig
) -> tuple[StreamResult, tuple[Realignment, ...], tuple[MeanUpdate, ...]]:
    """tracking-dssm on standardised ``features`` (n, d); also its re-alignments and class-mean
    updates. Like the re-alignment, the tracker reads only features, so its updates are
    decided first and the batch engine then applies each from the tick after it."""
    alignment, aligner_document = model.alignment, model.document.alignment
    tracker = model.new_tracker()
    if alignment is None or aligner_document is None or tracker is None:
        raise InvalidInputError(f"model of method {model.document.method} does not track")
    stream = align_stream(alignment, aligner_document.settings, features, aligner_document.shift)
    updates = track_stream(tracker, stream.features)
    columns = alignment.emg_columns
    changes = [
        (update.tick, partial(shift_learner_means, change=update.change, emg_columns=columns))
        for update in updates
    ]
    result = run_stream(model.ensemble, config, stream.features, ensemble_changes=changes)
    return result, stream.realignments, updates


def run_tracked_per_sample(
    model: Model, features: FloatArray, config: AlgorithmConfig
) -> tuple[StreamResult, tuple[Realignment, ...], tuple[MeanUpdate, ...]]:
    """``run_tracked`` tick by tick in the per-sample engine the services run (the reference
    the tests hold the batch path equal to)."""
    stream = DeviceStream(model.ensemble, config, model.new_aligner(), model.new_tracker())
    n = features.shape[0]
    intents = np.empty(n, dtype=np.int8)
    commands = np.empty(n, dtype=np.int8)
    ensemble = np.empty((3, n))
    entropies = np.empty((model.ensemble.size, n))
    update_ticks: list[int] = []
    for tick in range(n):
        before = stream.oracle.oracle_updates
        output = stream.step(features[tick])
        intents[tick], commands[tick] = int(output.intent), int(output.command)
        ensemble[:, tick], entropies[:, tick] = output.ensemble, output.entropies
        if stream.oracle.oracle_updates > before:
            update_ticks.append(tick)
    result = StreamResult(
        intents=intents,
        commands=commands,
        ensemble=ensemble,
        entropies=entropies,
        update_ticks=tuple(update_ticks),
        final_ensemble=stream.inference.ensemble,
    )
    return result, tuple(stream.realignments), tuple(stream.mean_updates)


def evaluate(
    *,
    train_recording: Recording,
    tests: Sequence[Recording],
    methods: Sequence[Method] = METHODS,
    full_recording: Recording | None = None,
    seed: int = 0,
    subsets: Sequence[Sequence[int]] | None = None,
    thresholds: Thresholds | None = None,
) -> list[EvaluationRow]:
    """Every method on every test recording. se-full needs ``full_recording``; without it it
    is left out (the caller reports that)."""
    rows = []
    for method in methods:
        source = full_recording if method == "se-full" else train_recording
        if source is None:
            continue
        model = train(method, source, seed=seed, subsets=subsets)
        rows.extend(evaluate_model(model, tests, thresholds))
    return rows


def evaluate_model(
    model: Model, tests: Sequence[Recording], thresholds: Thresholds | None = None
) -> list[EvaluationRow]:
    """A trained model (e.g. from ``orthosis train`` or a live snapshot) on every test."""
    rows = []
    for test in tests:
        if test.labels is None:
            raise InvalidInputError(f"test recording {test.name!r} has no labels")
        result, realignments = run_model_aligned(model, test, thresholds)
        rows.append(
            EvaluationRow(
                method=model.document.method,
                recording=test.name,
                motor_command_accuracy=motor_command_accuracy(result.commands, test.labels),
                oracle_updates=result.oracle_updates,
                ticks=test.n_ticks,
                realignments=realignments,
            )
        )
    return rows


@dataclass(frozen=True)
class MethodSummary:
    method: Method
    mean: float
    std: float
    p_value_vs_reference: float  # NaN for the reference itself or when undefined
    # One-sided rank-sum p of "method > dssm-partial" (our methods; NaN for the paper's).
    p_value_over_reference: float = math.nan


def summarise(rows: Sequence[EvaluationRow]) -> list[MethodSummary]:
    """Mean ± sample std per method, the one-sided rank-sum p of dssm-partial > method, and
    for our methods also the p of method > dssm-partial."""
    by_method: dict[Method, list[float]] = {}
    for row in rows:
        by_method.setdefault(row.method, []).append(row.motor_command_accuracy)
    reference = by_method.get(REFERENCE_METHOD, [])
    summaries = []
    for method, values in by_method.items():
        std = statistics.stdev(values) if len(values) > 1 else 0.0
        p = math.nan if method == REFERENCE_METHOD else rank_sum_greater(reference, values)
        over = (
            rank_sum_greater(values, reference) if method in OUR_METHODS and reference else math.nan
        )
        summaries.append(MethodSummary(method, float(np.mean(values)), std, p, over))
    return summaries
