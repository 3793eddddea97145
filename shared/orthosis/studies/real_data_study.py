"""The real-data study: the paper's four methods, two within-session supervised
ceilings and an always-extend baseline on the lab recordings, MyoDisCo and Côté-Allard, per
subject and test session.

Protocols (sources in ``datasets.recording_source`` syntax, relative to the data folder):

- ``lab-short``: partial methods train on ``jx_02_short`` (11 s); se-full is skipped; tests
  ``jx_00``, ``jx_01``, ``jx_30``, ``jx_60``.
- ``lab-30s``: partial ``jx_00#seconds=0-30``; se-full ``jx_00#seconds=0-70`` (its first
  half); tests ``jx_00#seconds=70-``, ``jx_01``, ``jx_30``, ``jx_60``.
- ``lab-emg-motor`` and ``lab-emg-only``: the multimodal lab sessions of ``dm`` and ``av``
  (EMG and motor position), with every feature and with e1..e8 only; the protocol is in
  ``studies.multimodal_protocols``.
- ``myodisco``: partial ``S<n>/day1#reps=0-2``; se-full ``S<n>/day1#reps=0-9``; tests
  ``S<n>/day1#reps=10-19``, ``S<n>/day2``, ``S<n>/positions/<1..4>``.
- ``cote-allard``: partial ``<s>/training0#cycles=0``; se-full ``<s>/training0`` (cycles
  0–3); tests ``<s>/Test0``, ``<s>/Test1``.

se-full needs a larger labelled portion that no test overlaps; ``lab-short`` has none (every
other recording of that day is a test), so se-full is left out there.

References beside the methods, per test recording: ``ceiling-lda``, one LDA on all eight
channels (the se pipeline) trained on the first half of the test recording's ticks and
scored on its second half; ``ceiling-sm``, the same with the sm-partial ensemble; and
``always-extend``, a device that never moves (the share of ticks whose true command is
"extend"), which is what a method scores when it never detects "open". Methods are also
scored on the second half alone so that they can be compared with the ceilings on the same
ticks. sm-/dssm-partial (and ceiling-sm) run once per seed and are averaged over the seeds;
the se methods have no randomness and run once.

Every method is scored at two threshold rules (``StudyRow.threshold_rule``): "0.5", every
threshold at the default, and "suggested", the thresholds that
``algorithm.threshold_suggestion`` finds for that method and seed on the method's own
training recording (the calibration; se-full's larger portion for se-full) — no test is
looked at. The references stay at 0.5: they are yardsticks, not contenders.
"""

from __future__ import annotations

import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from orthosis.algorithm.algorithm_config import Thresholds
from orthosis.algorithm.methods import OUR_METHODS, parse_method, train
from orthosis.algorithm.threshold_suggestion import ThresholdRule, suggest_thresholds
from orthosis.datasets.recording_source import load_source, tick_range
from orthosis.datasets.roam_csv import emg_only
from orthosis.errors import InvalidInputError
from orthosis.intents import Intent, MotorCommand, motor_commands
from orthosis.model.model_file import Method, Model
from orthosis.recording import Recording
from orthosis.studies.evaluation import (
    REFERENCE_METHOD,
    EvaluationRow,
    run_model_aligned,
    summarise,
)
from orthosis.studies.metrics import motor_command_accuracy, rank_sum_greater, signed_rank_greater

CEILING_LDA = "ceiling-lda"
CEILING_ENSEMBLE = "ceiling-sm"
ALWAYS_EXTEND = "always-extend"
REFERENCES = (CEILING_LDA, CEILING_ENSEMBLE, ALWAYS_EXTEND)
DATASETS = ("lab", "myodisco", "myoarmband")
SEEDED_METHODS: tuple[Method, ...] = ("sm-partial", "dssm-partial", "aligned-dssm", "tracking-dssm")
LAB_SESSION = Path("roam-orthosis") / "2022_12_14"
MYODISCO_POSITIONS = (1, 2, 3, 4)


@dataclass(frozen=True)
class StudyProtocol:
    """One subject's calibration, se-full training and test sources (absolute selectors)."""

    name: str
    subject: str
    calibration: str
    full: str | None
    tests: tuple[tuple[str, str], ...]  # (session label, source)
    emg_only: bool = False  # drop every feature but e1..e8 (the multimodal lab files' motor)


@dataclass(frozen=True)
class StudyRow:
    """One method (or reference) on one test session, means over seeds: motor-command
    accuracy on the whole test and on its second half (where the ceilings are scored), the
    share of ticks of each true intent predicted as that intent (3,), oracle updates; the
    threshold rule and, per seed, the thresholds (L^R, L^O, L^C) it ran at."""

    protocol: str
    subject: str
    session: str
    method: str
    accuracy: float
    second_half_accuracy: float
    intent_recall: tuple[float, float, float]
    seed_accuracies: tuple[float, ...]
    oracle_updates: float
    ticks: int
    realignments: float = 0.0  # aligned-dssm's re-alignments per run (0 for the others)
    threshold_rule: ThresholdRule = "0.5"
    seed_thresholds: tuple[tuple[float, float, float], ...] = ()


@dataclass(frozen=True)
class StudyResult:
    rows: tuple[StudyRow, ...]
    skipped: tuple[str, ...]  # one message per data set (or subject) that was not run
    seeds: tuple[int, ...]


def lab_protocols(root: Path) -> list[StudyProtocol]:
    # Imported here: multimodal_protocols builds its protocols from this module's types.
    from orthosis.studies.multimodal_protocols import multimodal_protocols  # noqa: PLC0415

    folder = root / LAB_SESSION
    tests = tuple((name, str(folder / f"{name}.csv")) for name in ("jx_01", "jx_30", "jx_60"))
    jx_00 = str(folder / "jx_00.csv")
    return [
        StudyProtocol(
            "lab-short", "jx", str(folder / "jx_02_short.csv"), None, (("jx_00", jx_00), *tests)
        ),
        StudyProtocol(
            "lab-30s",
            "jx",
            f"{jx_00}#seconds=0-30",
            f"{jx_00}#seconds=0-70",
            (("jx_00 from 70 s", f"{jx_00}#seconds=70-"), *tests),
        ),
        *multimodal_protocols(root),
    ]


def myodisco_protocol(subject_dir: Path) -> StudyProtocol:
    day1 = subject_dir / "day1"
    tests = [("day1 reps 10-19", f"{day1}#reps=10-19"), ("day2", str(subject_dir / "day2"))]
    tests += [
        (f"position {p}", str(subject_dir / "positions" / str(p))) for p in MYODISCO_POSITIONS
    ]
    return StudyProtocol(
        "myodisco", subject_dir.name, f"{day1}#reps=0-2", f"{day1}#reps=0-9", tuple(tests)
    )


def myoarmband_protocol(subject_dir: Path) -> StudyProtocol:
    training = subject_dir / "training0"
    tests = tuple((name, str(subject_dir / name)) for name in ("Test0", "Test1"))
    return StudyProtocol(
        "cote-allard", subject_dir.name, f"{training}#cycles=0", str(training), tests
    )


def protocols(
    root: Path, datasets: Sequence[str] = DATASETS, subjects: Sequence[str] | None = None
) -> tuple[list[StudyProtocol], list[str]]:
    """The protocols whose data is present under ``root``, and a message per data set that
    is absent (or has none of ``subjects``)."""
    found: list[StudyProtocol] = []
    skipped: list[str] = []
    for dataset in datasets:
        if dataset not in DATASETS:
            raise InvalidInputError(f"unknown data set {dataset!r}; choose from {DATASETS}")
        folder = root / LAB_SESSION if dataset == "lab" else root / dataset
        if not folder.is_dir():
            skipped.append(f"{dataset}: skipped, no data folder at {folder}")
            continue
        if dataset == "lab":
            candidates = lab_protocols(root)
        else:
            make = myodisco_protocol if dataset == "myodisco" else myoarmband_protocol
            candidates = [make(child) for child in sorted(folder.iterdir()) if child.is_dir()]
        chosen = [p for p in candidates if subjects is None or p.subject in subjects]
        if not chosen:
            skipped.append(f"{dataset}: skipped, none of the subjects {list(subjects or [])}")
        found += chosen
    return found, skipped


@dataclass(frozen=True)
class _Score:
    accuracy: float
    second_half_accuracy: float
    intent_recall: tuple[float, float, float]
    oracle_updates: int
    realignments: int = 0


def _score(model: Model, test: Recording, thresholds: Thresholds | None = None) -> _Score:
    if test.labels is None:
        raise InvalidInputError(f"test recording {test.name!r} has no labels")
    result, realignments = run_model_aligned(model, test, thresholds)
    truth = motor_commands(test.labels)
    middle = test.n_ticks // 2
    recall = [
        float(np.mean(result.intents[test.labels == c] == c)) if np.any(test.labels == c) else 0.0
        for c in Intent
    ]
    return _Score(
        accuracy=motor_command_accuracy(result.commands, test.labels),
        second_half_accuracy=float(np.mean(result.commands[middle:] == truth[middle:])),
        intent_recall=(recall[0], recall[1], recall[2]),
        oracle_updates=result.oracle_updates,
        realignments=len(realignments),
    )


def halves(test: Recording) -> tuple[Recording, Recording]:
    """The first and second half of a recording's ticks (split at n // 2)."""
    middle = test.n_ticks // 2
    return (
        tick_range(test, 0, middle, f"{test.name} first half"),
        tick_range(test, middle, test.n_ticks, f"{test.name} second half"),
    )


def _row(
    protocol: StudyProtocol,
    session: str,
    method: str,
    scores: Sequence[_Score],
    ticks: int,
    rule: ThresholdRule = "0.5",
    thresholds: Sequence[Thresholds] = (),
) -> StudyRow:
    """Average the scores of one method's seeds (one score if it has no randomness), run at
    ``thresholds`` (one per seed; none given: the default 0.5) by threshold ``rule``."""
    accuracies = tuple(s.accuracy for s in scores)
    recall = np.mean([s.intent_recall for s in scores], axis=0)
    return StudyRow(
        protocol=protocol.name,
        subject=protocol.subject,
        session=session,
        method=method,
        accuracy=float(np.mean(accuracies)),
        second_half_accuracy=float(np.mean([s.second_half_accuracy for s in scores])),
        intent_recall=(float(recall[0]), float(recall[1]), float(recall[2])),
        seed_accuracies=accuracies,
        oracle_updates=float(np.mean([s.oracle_updates for s in scores])),
        ticks=ticks,
        realignments=float(np.mean([s.realignments for s in scores])),
        threshold_rule=rule,
        seed_thresholds=tuple(t.as_tuple() for t in thresholds or [Thresholds()] * len(scores)),
    )


def protocol_source(protocol: StudyProtocol, source: str) -> Recording:
    """One of the protocol's sources, loaded with the features the protocol keeps."""
    recording = load_source(source)
    return emg_only(recording) if protocol.emg_only else recording


def run_protocol(protocol: StudyProtocol, seeds: Sequence[int]) -> list[StudyRow]:
    """Every method, both ceilings and the always-extend baseline on every test session."""
    calibration = protocol_source(protocol, protocol.calibration)
    full = protocol_source(protocol, protocol.full) if protocol.full is not None else None
    models: dict[str, list[Model]] = {}
    if full is not None:
        models["se-full"] = [train("se-full", full)]
    models["se-partial"] = [train("se-partial", calibration)]
    for method in SEEDED_METHODS:
        models[method] = [train(method, calibration, seed=seed) for seed in seeds]
    suggested = {
        name: [
            suggest_thresholds(
                parse_method(name),
                full if name == "se-full" and full is not None else calibration,
                seed=seed,
            ).thresholds
            for seed in (seeds if name in SEEDED_METHODS else (0,))  # se: train's seed 0
        ]
        for name in models
    }
    rows: list[StudyRow] = []
    for session, source in protocol.tests:
        test = protocol_source(protocol, source)
        for name, per_seed in models.items():
            scores = [_score(model, test) for model in per_seed]
            rows.append(_row(protocol, session, name, scores, test.n_ticks))
        for name, per_seed in models.items():
            thresholds = suggested[name]
            scores = [_score(m, test, t) for m, t in zip(per_seed, thresholds, strict=True)]
            rows.append(
                _row(protocol, session, name, scores, test.n_ticks, "suggested", thresholds)
            )
        first, second = halves(test)
        ceilings: tuple[tuple[str, Method, Sequence[int]], ...] = (
            (CEILING_LDA, "se-partial", seeds[:1]),  # no randomness: one run
            (CEILING_ENSEMBLE, "sm-partial", seeds),
        )
        for ceiling, ceiling_method, ceiling_seeds in ceilings:
            # Scored on the second half only, so that is also its second-half accuracy.
            scores = [
                replace(score, second_half_accuracy=score.accuracy)
                for score in (
                    _score(train(ceiling_method, first, seed=s), second) for s in ceiling_seeds
                )
            ]
            rows.append(_row(protocol, session, ceiling, scores, second.n_ticks))
        labels = test.labels
        if labels is not None:  # _score has refused an unlabelled test already
            rows.append(
                _row(protocol, session, ALWAYS_EXTEND, [_always_extend(labels)], test.n_ticks)
            )
    return rows


def rows_of_rule(rows: Sequence[StudyRow], rule: ThresholdRule) -> list[StudyRow]:
    """The methods' rows at threshold ``rule`` and the references (always at 0.5)."""
    return [r for r in rows if r.threshold_rule == rule or r.method in REFERENCES]


def _always_extend(labels: NDArray[np.int8]) -> _Score:
    """A device that never moves: the share of ticks whose true command is "extend"."""
    extend = motor_commands(labels) == MotorCommand.EXTEND_TENDON
    middle = labels.shape[0] // 2
    recall = (1.0, 0.0, 0.0)  # it always says relax
    return _Score(float(np.mean(extend)), float(np.mean(extend[middle:])), recall, 0)


def run_study(
    root: Path,
    seeds: Sequence[int],
    *,
    datasets: Sequence[str] = DATASETS,
    subjects: Sequence[str] | None = None,
    progress: Callable[[StudyProtocol], None] | None = None,
) -> StudyResult:
    """Every present protocol; ``progress`` is told of each before it runs."""
    if not seeds:
        raise InvalidInputError("the study needs at least one ensemble seed")
    found, skipped = protocols(root, datasets, subjects)
    rows: list[StudyRow] = []
    for protocol in found:
        if progress is not None:
            progress(protocol)
        rows += run_protocol(protocol, seeds)
    return StudyResult(tuple(rows), tuple(skipped), tuple(seeds))


@dataclass(frozen=True)
class Summary:
    """Mean ± sample std of one method over a set of (subject, session) results, its mean on
    the second halves, and the one-sided rank-sum p of "dssm-partial is better" (NaN for
    itself or when undefined)."""

    method: str
    mean: float
    std: float
    second_half_mean: float
    p_value_vs_reference: float
    count: int
    # Our methods only (NaN otherwise): one-sided p of "method > dssm-partial", rank-sum as
    # above and Wilcoxon signed-rank paired by test recording (the stronger test here).
    p_value_over_reference: float = float("nan")
    p_paired_over_reference: float = float("nan")


def summarise_rows(rows: Sequence[StudyRow]) -> list[Summary]:
    """Per method over ``rows`` (seed means) with ``evaluation.summarise``; the references
    (ceilings, always-extend) get the same statistics and the same rank-sum test by hand.
    The methods' rows must share one threshold rule (``rows_of_rule``)."""
    names = list(dict.fromkeys(r.method for r in rows))
    methods = [r for r in rows if r.method not in REFERENCES]
    rules = sorted({r.threshold_rule for r in methods})
    if len(rules) > 1:
        raise InvalidInputError(
            f"summarise one threshold rule at a time (rows_of_rule), got rules {rules}"
        )
    as_evaluation = [
        EvaluationRow(parse_method(r.method), f"{r.subject}/{r.session}", r.accuracy, 0, r.ticks)
        for r in methods
    ]
    by_name = {s.method: s for s in summarise(as_evaluation)}
    reference = [r.accuracy for r in rows if r.method == REFERENCE_METHOD]
    out = []
    for name in names:
        chosen = [r for r in rows if r.method == name]
        halves_mean = float(np.mean([r.second_half_accuracy for r in chosen]))
        if name in by_name:
            s = by_name[name]
            paired = float("nan")
            if name in OUR_METHODS and len(reference) == len(chosen):
                paired = signed_rank_greater([r.accuracy for r in chosen], reference)
            out.append(
                Summary(
                    name,
                    s.mean,
                    s.std,
                    halves_mean,
                    s.p_value_vs_reference,
                    len(chosen),
                    s.p_value_over_reference,
                    paired,
                )
            )
            continue
        values = [r.accuracy for r in chosen]
        std = statistics.stdev(values) if len(values) > 1 else 0.0
        p = rank_sum_greater(reference, values)
        out.append(Summary(name, float(np.mean(values)), std, halves_mean, p, len(chosen)))
    return out
