"""Per-subject thresholds suggested from the calibration recording alone, by blocked
cross-validation inside it: the paper's experimenter tunes L^R, L^O, L^C by hand; this is the
same tuning done by a written rule, so every method can be compared at it.

The rule (``RULE``). Folds are contiguous in time and their boundaries are the midpoints of
the label segments (runs of one intent), so each held-out fold holds at least one transition
and its training part still holds the other half of both neighbouring segments — a
calibration with one open and one close hold (``jx_02_short``, 11 s) gives four folds, one per
transition. Longer calibrations group neighbouring transitions into ``MAX_FOLDS`` folds, so
the cost stays four trainings and four short runs. Each fold's model is trained with
``methods.train`` (same method and seed) on the other folds, run from the initial stream
state over the held-out fold, and scored by motor-command accuracy; the score of a candidate
is the share of all held-out ticks whose command is right.

One value is tuned, shared by L^O and L^C: an 11-s calibration holds one open and one close,
too little to fit them apart. L^R stays at the default, because motor-command accuracy cannot
see it: an accepted relax repeats the previous command, exactly as a rejected one keeps the
previous intent. Ties go to the candidate nearest 0.5, then to the higher one (fewer switches).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from orthosis.algorithm.algorithm_config import Thresholds
from orthosis.algorithm.ensemble import threshold_intents
from orthosis.algorithm.methods import train
from orthosis.array_types import FloatArray
from orthosis.errors import InvalidInputError
from orthosis.intents import INITIAL_INTENT, N_CLASSES, Intent, motor_commands
from orthosis.model.model_file import Method
from orthosis.recording import Recording
from orthosis.studies.evaluation import run_model

RULE: Literal["blocked-cv-shared-open-close"] = "blocked-cv-shared-open-close"
# How a study sets a method's thresholds: the default, or this module's suggestion from the
# method's own calibration recording.
ThresholdRule = Literal["0.5", "suggested"]
THRESHOLD_RULES: tuple[ThresholdRule, ...] = ("0.5", "suggested")
DEFAULT_THRESHOLD = 0.5
# Below 1/3 every argmax is accepted (three probabilities summing to one), so 0.30 already
# is "switch at once"; 0.70 demands a clear majority.
SHARED_GRID: tuple[float, ...] = tuple(round(0.30 + 0.05 * i, 2) for i in range(9))
MAX_FOLDS = 4
# A held-out fold shorter than this is mostly the 0.25-s median filter settling from the
# initial state, which says little about a threshold.
MIN_FOLD_TICKS = 100


class FoldSpan(BaseModel):
    """Held-out ticks ``[start, stop)`` of the calibration and the transitions inside."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    start: int = Field(ge=0)
    stop: int = Field(gt=0)
    transitions: int = Field(ge=1)


class ThresholdSuggestion(BaseModel):
    """The suggested thresholds and how they were found: the rule, the method and seed, the
    folds, the candidate values of L^O = L^C with their cross-validated motor-command
    accuracy (``scores[i]`` belongs to ``grid[i]``), and the score at the default 0.5."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    thresholds: Thresholds
    rule: Literal["blocked-cv-shared-open-close"] = RULE
    method: Method
    seed: int
    recording: str
    ticks: int
    folds: tuple[FoldSpan, ...]
    grid: tuple[float, ...]
    scores: tuple[float, ...]
    score_at_default: float
    suggested_score: float


def suggest_thresholds(
    method: Method,
    calibration: Recording,
    *,
    seed: int = 0,
    grid: Sequence[float] = SHARED_GRID,
    max_folds: int = MAX_FOLDS,
) -> ThresholdSuggestion:
    """Thresholds for ``method`` from the labelled ``calibration`` alone (the module's rule).

    ``InvalidInputError`` when the calibration has no labels, lacks an intent, or would give
    a held-out fold shorter than ``MIN_FOLD_TICKS`` or without a transition; or when ``grid``
    holds a value outside [0, 1].
    """
    candidates = _candidates(grid)
    folds = blocked_folds(calibration, max_folds)
    labels = calibration.labels
    assert labels is not None  # blocked_folds refuses an unlabelled recording
    correct = np.zeros(len(candidates), dtype=np.int64)
    for fold in folds:
        held_out = _ticks(calibration, np.arange(fold.start, fold.stop), "held-out")
        rest = np.r_[0 : fold.start, fold.stop : calibration.n_ticks]
        model = train(method, _ticks(calibration, rest, "training"), seed=seed)
        # The thresholds change neither the ensemble's output nor the oracle (it reads the
        # learners' entropies), so one run serves every candidate.
        ensemble = run_model(model, held_out).ensemble
        truth = motor_commands(labels[fold.start : fold.stop])
        for i, value in enumerate(candidates):
            commands = _commands(ensemble, value)
            correct[i] += int(np.count_nonzero(commands == truth))
    held_out_ticks = sum(fold.stop - fold.start for fold in folds)
    best = _choose(candidates, correct)
    default = candidates.index(DEFAULT_THRESHOLD)
    return ThresholdSuggestion(
        thresholds=Thresholds(relax=DEFAULT_THRESHOLD, open=best, close=best),
        method=method,
        seed=seed,
        recording=calibration.name,
        ticks=calibration.n_ticks,
        folds=folds,
        grid=candidates,
        scores=tuple(float(c) / held_out_ticks for c in correct),
        score_at_default=float(correct[default]) / held_out_ticks,
        suggested_score=float(correct[candidates.index(best)]) / held_out_ticks,
    )


def blocked_folds(calibration: Recording, max_folds: int = MAX_FOLDS) -> tuple[FoldSpan, ...]:
    """Contiguous folds cut at label-segment midpoints: min(transitions, ``max_folds``) of
    them, neighbouring transitions grouped evenly, together covering every tick once."""
    labels = calibration.labels
    name = calibration.name
    if labels is None:
        raise InvalidInputError(f"calibration {name!r} has no labels to suggest thresholds from")
    if max_folds < 2:
        raise InvalidInputError(f"max_folds must be at least 2, got {max_folds}")
    missing = [Intent(c).name.lower() for c in range(N_CLASSES) if not np.any(labels == c)]
    if missing:
        raise InvalidInputError(f"calibration {name!r} has no {' and no '.join(missing)} ticks")
    changes = np.flatnonzero(np.diff(labels)) + 1  # first tick of every segment but the first
    transitions = changes.shape[0]  # at least 2: all three intents are present
    starts = np.r_[0, changes]
    stops = np.r_[changes, labels.shape[0]]
    midpoints = (starts + stops) // 2  # of segments 0 .. transitions
    count = min(transitions, max_folds)
    # Fold j ends at the midpoint of the segment after its last transition.
    last = [round((j + 1) * transitions / count) for j in range(count)]
    bounds = [0, *(int(midpoints[t]) for t in last[:-1]), calibration.n_ticks]
    folds = []
    for start, stop in itertools.pairwise(bounds):
        # Counted, not assumed: a one-tick segment's midpoint is its own first tick.
        inside = int(np.count_nonzero((changes > start) & (changes < stop)))
        if stop - start < MIN_FOLD_TICKS or inside == 0:
            raise InvalidInputError(
                f"calibration {name!r} is too short to cross-validate thresholds: held-out "
                f"fold {start}..{stop} has {stop - start} ticks (at least {MIN_FOLD_TICKS} "
                f"needed) and {inside} transition(s) (at least 1 needed)"
            )
        folds.append(FoldSpan(start=start, stop=stop, transitions=inside))
    return tuple(folds)


def _candidates(grid: Sequence[float]) -> tuple[float, ...]:
    """The grid, sorted, with the default added: its score is always reported."""
    bad = [value for value in grid if not 0.0 <= value <= 1.0]
    if bad:
        raise InvalidInputError(f"threshold grid values must lie in [0, 1], got {bad}")
    return tuple(sorted({float(value) for value in grid} | {DEFAULT_THRESHOLD}))


def _choose(candidates: tuple[float, ...], correct: NDArray[np.int64]) -> float:
    """The best-scoring candidate; ties nearest 0.5, then the higher one."""
    best = int(correct.max())
    tied = [value for value, c in zip(candidates, correct, strict=True) if c == best]
    return min(tied, key=lambda value: (abs(value - DEFAULT_THRESHOLD), -value))


def _commands(ensemble: FloatArray, value: float) -> NDArray[np.int8]:
    """Motor commands of the ensemble output (3, m) at L^O = L^C = ``value``."""
    intents = threshold_intents(ensemble, (DEFAULT_THRESHOLD, value, value), int(INITIAL_INTENT))
    return motor_commands(intents)


def _ticks(recording: Recording, ticks: NDArray[np.int64], part: str) -> Recording:
    """The given ticks of ``recording`` (copies). A training part may join two pieces: the
    learners fit per-class statistics, so the seam in time does not matter to them."""
    assert recording.labels is not None
    return Recording(
        name=f"{recording.name} {part}",
        tick_time_ns=recording.tick_time_ns[ticks],
        features=recording.features[ticks],
        feature_names=recording.feature_names,
        labels=recording.labels[ticks],
    )
