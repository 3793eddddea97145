"""The paper's study (Sec. VI-B, Table II, Fig. 3) on synthetic subjects.

Per subject (``SimulatedSubject(first_subject_seed + i)``, every effect on by default) five
recordings, each with its own armband placement (re-seat) and fresh fatigue: recording 0
the abbreviated protocol (trains se-partial, sm-partial, dssm-partial and ours, aligned-dssm
and tracking-dssm), recording 1 the complete protocol (trains se-full), recordings 2–4
complete test recordings. The ensemble methods are trained once per ensemble seed; the se
methods have no randomness and are trained once. Every model runs over each test recording
in the batch engine (tracking-dssm in the per-sample engine), from the initial stream
state, and is scored by motor-command accuracy — at both threshold rules:
0.5, and the thresholds suggested from the model's own training recording
(``algorithm.threshold_suggestion``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from orthosis.algorithm.algorithm_config import Thresholds
from orthosis.algorithm.batch import StreamResult
from orthosis.algorithm.methods import PAPER_METHODS, train
from orthosis.algorithm.threshold_suggestion import ThresholdRule, suggest_thresholds
from orthosis.errors import InvalidInputError
from orthosis.features.feature_stage import EmgKind
from orthosis.intents import motor_commands
from orthosis.model.model_file import Method, Model
from orthosis.protocols import ScriptedSession
from orthosis.recording import Recording
from orthosis.sim.simulated_subject import (
    ProtocolScript,
    SimulatedSubject,
    SimulatorEffects,
    streams_to_recording,
)
from orthosis.studies.evaluation import run_model
from orthosis.studies.metrics import motor_command_accuracy

SEEDED_METHODS: tuple[Method, ...] = (
    "sm-partial",
    "dssm-partial",
    "aligned-dssm",
    "tracking-dssm",
)
CALIBRATION_RECORDING, FULL_RECORDING, FIRST_TEST_RECORDING = 0, 1, 2


class ExperimentConfig(BaseModel):
    """What to run. Subjects are S1..Sn with simulator seeds ``first_subject_seed`` + i."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    subjects: int = Field(5, ge=1, le=100)
    seeds: tuple[int, ...] = Field((0, 1, 2), min_length=1)
    test_recordings: int = Field(3, ge=1, le=20)
    first_subject_seed: int = Field(1, ge=0)
    emg_kind: EmgKind = "envelope"
    effects: SimulatorEffects = SimulatorEffects()

    def subject_seed(self, index: int) -> int:
        return self.first_subject_seed + index


@dataclass(frozen=True)
class ExperimentRow:
    """One method (and ensemble seed; None for the se methods) on one test recording, at
    one threshold rule."""

    subject: str
    subject_seed: int
    test: int  # 1-based index of the test recording
    method: Method
    seed: int | None
    accuracy: float
    oracle_updates: int
    ticks: int
    threshold_rule: ThresholdRule = "0.5"


@dataclass(frozen=True)
class FigureTrace:
    """Everything Fig. 3 shows for one test recording: tick times (n,) in s, the true
    motor commands (n,) int8, each method's predicted commands (n,) int8, DSSM-partial's
    ensemble confidences (3, n) for relax, open, close and its thresholds, its oracle
    update ticks, the true intents (n,) int8, and the conditions as (title, start s, end s)."""

    subject: str
    test: int
    seed: int
    times_s: NDArray[np.float64]
    true_intents: NDArray[np.int8]
    true_commands: NDArray[np.int8]
    predicted_commands: dict[Method, NDArray[np.int8]]
    accuracies: dict[Method, float]
    confidences: NDArray[np.float64]
    thresholds: tuple[float, float, float]
    update_ticks: tuple[int, ...]
    conditions: tuple[tuple[str, float, float], ...]


@dataclass(frozen=True)
class ExperimentResult:
    config: ExperimentConfig
    rows: tuple[ExperimentRow, ...]
    figure: FigureTrace | None
    seconds: float  # wall time of the run


@dataclass(frozen=True)
class _SubjectData:
    calibration: Recording
    full: Recording
    tests: tuple[tuple[Recording, ScriptedSession], ...]


def simulate_subject(config: ExperimentConfig, index: int) -> _SubjectData:
    """The five (or 2 + test_recordings) recordings of subject ``index``."""
    seed = config.subject_seed(index)
    subject = SimulatedSubject(seed, config.effects)

    def record(recording: int) -> tuple[Recording, ScriptedSession]:
        script: ProtocolScript = "abbreviated" if recording == CALIBRATION_RECORDING else "complete"
        protocol = subject.protocol(script, recording=recording)
        streams = subject.perform(protocol, recording=recording, emg_kind=config.emg_kind)
        return streams_to_recording(streams, f"S{index + 1}-{script}-r{recording}"), protocol

    tests = tuple(record(FIRST_TEST_RECORDING + t) for t in range(config.test_recordings))
    return _SubjectData(record(CALIBRATION_RECORDING)[0], record(FULL_RECORDING)[0], tests)


@dataclass(frozen=True)
class _Trained:
    method: Method
    seed: int | None
    model: Model
    suggested: Thresholds  # from the recording the model was trained on


def _models(config: ExperimentConfig, data: _SubjectData) -> list[_Trained]:
    def trained(method: Method, seed: int | None, source: Recording) -> _Trained:
        fixed = 0 if seed is None else seed  # the se methods ignore it
        model = train(method, source, seed=fixed)
        suggestion = suggest_thresholds(method, source, seed=fixed)
        return _Trained(method, seed, model, suggestion.thresholds)

    models = [trained("se-full", None, data.full), trained("se-partial", None, data.calibration)]
    for method in SEEDED_METHODS:
        models += [trained(method, s, data.calibration) for s in config.seeds]
    return models


def check_figure_choice(config: ExperimentConfig, subject: int | None, test: int) -> int:
    """The 1-based subject Fig. 3 shows (default the last); ``InvalidInputError`` naming a
    subject or test recording that the study does not have."""
    shown = config.subjects if subject is None else subject
    if not 1 <= shown <= config.subjects:
        raise InvalidInputError(f"figure subject {shown} is not one of 1..{config.subjects}")
    if not 1 <= test <= config.test_recordings:
        raise InvalidInputError(
            f"figure test recording {test} is not one of 1..{config.test_recordings}"
        )
    return shown


def run_experiment(
    config: ExperimentConfig,
    *,
    figure_subject: int | None = None,
    figure_test: int = 1,
    progress: Callable[[str], None] | None = None,
) -> ExperimentResult:
    """The whole study. Fig. 3 shows subject ``figure_subject`` (1-based; default the last,
    as the paper shows its S5), test ``figure_test``, ensemble seed ``config.seeds[0]``."""
    started = time.perf_counter()
    shown_subject = check_figure_choice(config, figure_subject, figure_test)
    rows: list[ExperimentRow] = []
    figure: FigureTrace | None = None
    for index in range(config.subjects):
        name = f"S{index + 1}"
        if progress is not None:
            progress(f"subject {name} (simulator seed {config.subject_seed(index)})")
        data = simulate_subject(config, index)
        models = _models(config, data)
        for number, (test, protocol) in enumerate(data.tests, start=1):
            shown = index + 1 == shown_subject and number == figure_test
            traces: dict[Method, tuple[Model, StreamResult, float]] = {}
            labels = test.labels
            if labels is None:  # simulated recordings are always labelled
                raise ValueError(f"test recording {test.name!r} has no labels")
            for trained in models:
                method, seed = trained.method, trained.seed
                rules: tuple[tuple[ThresholdRule, Thresholds | None], ...] = (
                    ("0.5", None),  # the model's own thresholds: the default 0.5
                    ("suggested", trained.suggested),
                )
                for rule, thresholds in rules:
                    result = run_model(trained.model, test, thresholds)
                    accuracy = motor_command_accuracy(result.commands, labels)
                    rows.append(
                        ExperimentRow(
                            subject=name,
                            subject_seed=config.subject_seed(index),
                            test=number,
                            method=method,
                            seed=seed,
                            accuracy=accuracy,
                            oracle_updates=result.oracle_updates,
                            ticks=test.n_ticks,
                            threshold_rule=rule,
                        )
                    )
                    if shown and rule == "0.5" and seed in (None, config.seeds[0]):
                        traces[method] = (trained.model, result, accuracy)
            if shown:
                figure = _figure_trace(name, number, config.seeds[0], test, protocol, traces)
    return ExperimentResult(config, tuple(rows), figure, time.perf_counter() - started)


def _figure_trace(
    subject: str,
    test_number: int,
    seed: int,
    test: Recording,
    protocol: ScriptedSession,
    traces: dict[Method, tuple[Model, StreamResult, float]],
) -> FigureTrace:
    labels = test.labels if test.labels is not None else np.zeros(test.n_ticks, dtype=np.int8)
    dssm_model, dssm, _ = traces["dssm-partial"]
    ordered = [m for m in PAPER_METHODS if m in traces]  # Fig. 3 shows the paper's four
    return FigureTrace(
        subject=subject,
        test=test_number,
        seed=seed,
        times_s=test.tick_time_ns / 1e9,
        true_intents=labels.copy(),
        true_commands=motor_commands(labels),
        predicted_commands={m: traces[m][1].commands for m in ordered},
        accuracies={m: traces[m][2] for m in ordered},
        confidences=dssm.ensemble,
        thresholds=dssm_model.document.algorithm.thresholds.as_tuple(),
        update_ticks=dssm.update_ticks,
        conditions=tuple(
            (condition.title, start / 1e9, end / 1e9)
            for condition, start, end in protocol.condition_spans()
        ),
    )


def seed_means(rows: Sequence[ExperimentRow]) -> list[ExperimentRow]:
    """One row per (subject, test, method, threshold rule): the seeded methods averaged over
    their seeds (seed None, oracle updates rounded), the se methods as they are."""
    groups: dict[tuple[str, int, Method, ThresholdRule], list[ExperimentRow]] = {}
    for row in rows:
        key = (row.subject, row.test, row.method, row.threshold_rule)
        groups.setdefault(key, []).append(row)
    merged = []
    for chosen in groups.values():
        first = chosen[0]
        merged.append(
            ExperimentRow(
                subject=first.subject,
                subject_seed=first.subject_seed,
                test=first.test,
                method=first.method,
                seed=None,
                accuracy=float(np.mean([r.accuracy for r in chosen])),
                oracle_updates=round(float(np.mean([r.oracle_updates for r in chosen]))),
                ticks=first.ticks,
                threshold_rule=first.threshold_rule,
            )
        )
    return merged
