"""Thresholds suggested by blocked cross-validation inside the calibration: the folds, the
choice on recordings built so that one answer is right, agreement with the batch engine run
at each candidate, determinism, and clear errors on recordings it cannot use."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from orthosis.algorithm.algorithm_config import Thresholds
from orthosis.algorithm.methods import train
from orthosis.algorithm.threshold_suggestion import (
    MAX_FOLDS,
    MIN_FOLD_TICKS,
    SHARED_GRID,
    ThresholdSuggestion,
    blocked_folds,
    suggest_thresholds,
)
from orthosis.errors import InvalidInputError
from orthosis.intents import Intent
from orthosis.model.model_file import Method
from orthosis.recording import EMG_FEATURE_NAMES, Recording
from orthosis.studies.evaluation import run_model
from orthosis.studies.metrics import motor_command_accuracy

RELAX, OPEN, CLOSE = Intent.RELAX, Intent.OPEN, Intent.CLOSE
MEANS = {
    RELAX: np.zeros(8),
    OPEN: np.r_[np.full(4, 3.0), np.zeros(4)],
    CLOSE: np.r_[np.zeros(4), np.full(4, 3.0)],
}
CYCLE = (RELAX, OPEN, RELAX, CLOSE)


def calibration(
    *,
    cycles: int = 2,
    segment_ticks: int = 150,
    twitch: float | None = None,
    seed: int = 1,
    labels_too: bool = True,
) -> Recording:
    """Relax / open / relax / close holds on eight EMG channels, ending relaxed. ``twitch``:
    50 ticks in the middle of every relax hold move that far towards the open mean while
    labelled relax — a twitch that a device should not follow."""
    rng = np.random.default_rng(seed)
    blocks, labels = [], []
    for intent in (*CYCLE * cycles, RELAX):
        x = MEANS[intent] + 0.5 * rng.standard_normal((segment_ticks, 8))
        if twitch is not None and intent == RELAX:
            middle = slice(segment_ticks // 3, segment_ticks // 3 + 50)
            x[middle] = twitch * MEANS[OPEN] + 0.5 * rng.standard_normal((50, 8))
        blocks.append(x + 5.0)
        labels.append(np.full(segment_ticks, int(intent), dtype=np.int8))
    features = np.concatenate(blocks)
    n = features.shape[0]
    return Recording(
        name="synthetic calibration",
        tick_time_ns=np.arange(n, dtype=np.int64) * 10_000_000,
        features=features,
        feature_names=EMG_FEATURE_NAMES,
        labels=np.concatenate(labels) if labels_too else None,
    )


def test_twitches_during_relax_make_the_highest_threshold_clearly_best() -> None:
    suggestion = suggest_thresholds("se-partial", calibration(twitch=0.7))
    best = max(SHARED_GRID)
    assert suggestion.thresholds == Thresholds(relax=0.5, open=best, close=best)
    assert suggestion.suggested_score == max(suggestion.scores)
    assert suggestion.suggested_score > suggestion.score_at_default + 0.1


def test_clean_holds_score_alike_everywhere_and_the_tie_goes_to_one_half() -> None:
    suggestion = suggest_thresholds("se-partial", calibration())
    assert len(set(suggestion.scores)) == 1
    assert suggestion.thresholds == Thresholds()
    assert suggestion.suggested_score == suggestion.score_at_default


@pytest.mark.parametrize("method", ["se-partial", "dssm-partial"])
def test_each_score_is_the_batch_engine_run_at_that_threshold_on_the_held_out_folds(
    method: Method,
) -> None:
    recording = calibration(twitch=0.6)
    assert recording.labels is not None
    suggestion = suggest_thresholds(method, recording, seed=3)
    for value, score in zip(suggestion.grid, suggestion.scores, strict=True):
        correct = 0.0
        for fold in suggestion.folds:
            held = np.arange(fold.start, fold.stop)
            rest = np.setdiff1d(np.arange(recording.n_ticks), held)
            model = train(method, subset(recording, rest), seed=3)
            result = run_model(model, subset(recording, held), Thresholds(open=value, close=value))
            labels = recording.labels[held]
            correct += motor_command_accuracy(result.commands, labels) * held.shape[0]
        assert score == pytest.approx(correct / recording.n_ticks, abs=1e-12)


def test_the_relax_threshold_cannot_change_a_motor_command() -> None:
    # Why the rule leaves L^R at 0.5: an accepted relax repeats the previous command.
    recording = calibration(twitch=0.6)
    model = train("dssm-partial", recording, seed=0)
    # 1.0: relax is never accepted, so the intent stays open or close through every relax.
    low, high = (run_model(model, recording, Thresholds(relax=r)) for r in (0.3, 1.0))
    assert not np.array_equal(low.intents, high.intents)  # the relax threshold did act
    assert np.array_equal(low.commands, high.commands)


def test_folds_are_contiguous_cover_every_tick_and_hold_a_transition_each() -> None:
    for cycles in (1, 2, 4):
        recording = calibration(cycles=cycles)
        folds = blocked_folds(recording)
        assert folds[0].start == 0
        assert folds[-1].stop == recording.n_ticks
        assert all(a.stop == b.start for a, b in itertools.pairwise(folds))
        assert len(folds) == min(4 * cycles, MAX_FOLDS)
        assert recording.labels is not None
        for fold in folds:
            inside = recording.labels[fold.start : fold.stop]
            assert np.count_nonzero(np.diff(inside)) == fold.transitions >= 1
        assert sum(f.transitions for f in folds) == 4 * cycles


def test_the_suggestion_is_deterministic_and_json_round_trips() -> None:
    recording = calibration(twitch=0.6)
    first = suggest_thresholds("sm-partial", recording, seed=5)
    second = suggest_thresholds("sm-partial", recording, seed=5)
    assert first == second
    text = json.dumps(first.model_dump(mode="json"))
    assert ThresholdSuggestion.model_validate_json(text) == first
    assert 0.5 in first.grid
    assert len(first.grid) == len(first.scores)
    assert first.score_at_default == first.scores[first.grid.index(0.5)]


def test_a_grid_without_one_half_still_reports_the_default_score() -> None:
    suggestion = suggest_thresholds("se-partial", calibration(twitch=0.7), grid=(0.6, 0.7))
    assert suggestion.grid == (0.5, 0.6, 0.7)


def test_an_unlabelled_calibration_is_refused() -> None:
    with pytest.raises(InvalidInputError, match="no labels"):
        suggest_thresholds("se-partial", calibration(labels_too=False))


def test_a_calibration_without_close_is_refused() -> None:
    recording = calibration()
    assert recording.labels is not None
    keep = np.flatnonzero(recording.labels != CLOSE)
    with pytest.raises(InvalidInputError, match="no close"):
        suggest_thresholds("se-partial", subset(recording, keep))


def test_a_calibration_too_short_for_its_folds_is_refused() -> None:
    with pytest.raises(InvalidInputError, match="too short"):
        suggest_thresholds("se-partial", calibration(segment_ticks=MIN_FOLD_TICKS // 3))


def test_grid_values_outside_zero_to_one_are_refused() -> None:
    with pytest.raises(InvalidInputError, match=r"\[0, 1\]"):
        suggest_thresholds("se-partial", calibration(), grid=(0.5, 1.5))


def subset(recording: Recording, ticks: np.ndarray) -> Recording:
    assert recording.labels is not None
    return Recording(
        name=recording.name,
        tick_time_ns=recording.tick_time_ns[ticks],
        features=recording.features[ticks],
        feature_names=recording.feature_names,
        labels=recording.labels[ticks],
    )
