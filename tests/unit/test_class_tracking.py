"""tracking-dssm's class-mean tracker: it stays out of the way where the calibration fits,
follows a drift where it does not, and its state survives documents and snapshots."""

from __future__ import annotations

import numpy as np
import pytest

from orthosis.algorithm.class_tracking import ClassTracker, shift_learner_means
from orthosis.algorithm.methods import train
from orthosis.algorithm.streaming import DeviceStream
from orthosis.errors import InvalidInputError
from orthosis.model.model_file import Model, model_from_dict, tracking_document
from orthosis.recording import EMG_FEATURE_NAMES, Recording
from orthosis.studies.evaluation import (
    run_model_aligned,
    run_tracked,
    run_tracked_per_sample,
    select_model_columns,
)
from orthosis.studies.metrics import motor_command_accuracy


def session(
    rng: np.random.Generator, n: int, gains: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Envelopes (n, 8) in holds of 1-3 s: open on electrodes 1-3, close on 5-7; ``gains``
    (8,) scale the activity above the rest level (a changed limb position, a new day)."""
    labels = np.empty(n, dtype=np.int8)
    position, intent = 0, 0
    while position < n:
        length = int(rng.integers(100, 300))
        labels[position : position + length] = intent
        position += length
        intent = (intent + 1) % 3
    activity = np.zeros((n, 8))
    activity[labels == 1, 0:3] = 30.0
    activity[labels == 2, 4:7] = 30.0
    if gains is not None:
        activity *= gains
    return 5.0 + activity + rng.gamma(4.0, 1.5, (n, 8)), labels


def recording(name: str, features: np.ndarray, labels: np.ndarray) -> Recording:
    ticks = np.arange(features.shape[0], dtype=np.int64) * 10_000_000
    return Recording(
        name=name,
        tick_time_ns=ticks,
        features=features,
        feature_names=EMG_FEATURE_NAMES,
        labels=labels,
    )


@pytest.fixture(scope="module")
def calibration() -> Recording:
    return recording("calibration", *session(np.random.default_rng(1), 1500))


def commands_of(method: str, calibration: Recording, test: Recording) -> np.ndarray:
    model = train(method, calibration, seed=3)  # type: ignore[arg-type]
    return run_model_aligned(model, test)[0].commands


def test_where_the_calibration_still_fits_it_equals_aligned_dssm(calibration: Recording) -> None:
    test = recording("same", *session(np.random.default_rng(2), 6000))
    model = train("tracking-dssm", calibration, seed=3)
    features = model.standardiser.transform(select_model_columns(model, test).features)
    tracker = model.new_tracker()
    assert tracker is not None
    updates = [u for row in features if (u := tracker.observe(row)) is not None]
    assert updates == []  # the gate never opened
    assert tracker.fit_gain is not None
    assert tracker.fit_gain < tracker.settings.gate_nats
    assert np.array_equal(
        commands_of("tracking-dssm", calibration, test),
        commands_of("aligned-dssm", calibration, test),
    )


def test_a_weaker_close_is_followed_and_recognised_again(calibration: Recording) -> None:
    # Close at half its calibration strength: the calibration reads much of it as rest. (At
    # a third, every close tick is confidently "relax" and there is nothing to follow.)
    gains = np.array([1.0, 1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 1.0])
    features, labels = session(np.random.default_rng(5), 9000, gains)
    test = recording("weaker close", features, labels)
    model = train("tracking-dssm", calibration, seed=3)
    standardised = model.standardiser.transform(features)
    result, _, updates = run_tracked(model, standardised, model.document.algorithm)
    engaged = [update for update in updates if update.engaged]
    assert engaged
    # The close mean moved down on the close electrodes, toward the weaker pattern.
    last = engaged[-1].offset
    assert np.all(last[2, 4:7] < -0.5)
    tracked = motor_command_accuracy(result.commands, labels)
    aligned = motor_command_accuracy(commands_of("aligned-dssm", calibration, test), labels)
    assert tracked > aligned + 0.05


@pytest.mark.parametrize("gain", [0.5, 1.0])
def test_the_batch_engine_equals_the_per_sample_engine(calibration: Recording, gain: float) -> None:
    gains = np.array([1.0, 1.0, 1.0, 1.0, gain, gain, gain, 1.0])
    features, _ = session(np.random.default_rng(7), 5000, gains)
    model = train("tracking-dssm", calibration, seed=3)
    standardised = model.standardiser.transform(features)
    config = model.document.algorithm
    reference, realigned, updates = run_tracked_per_sample(model, standardised, config)
    assert (len(updates) > 0) == (gain < 1.0)
    batch, batch_realigned, batch_updates = run_tracked(model, standardised, config)
    assert batch_realigned == realigned
    assert [u.tick for u in batch_updates] == [u.tick for u in updates]
    assert np.array_equal(batch.commands, reference.commands)
    assert np.array_equal(batch.intents, reference.intents)
    assert np.array_equal(batch.ensemble, reference.ensemble)
    assert batch.update_ticks == reference.update_ticks
    for ours, theirs in zip(
        batch.final_ensemble.learners, reference.final_ensemble.learners, strict=True
    ):
        assert np.array_equal(ours.means, theirs.means)


def test_learners_move_only_on_their_emg_channels(calibration: Recording) -> None:
    model = train("sm-partial", calibration, seed=3)
    change = np.arange(24, dtype=np.float64).reshape(3, 8)
    columns = (7, 6, 5, 4, 3, 2, 1, 0)  # electrode e is feature 7 - e
    moved = shift_learner_means(model.ensemble, change, columns)
    for subset, before, after in zip(
        model.ensemble.subsets, model.ensemble.learners, moved.learners, strict=True
    ):
        expected = np.stack([[change[c, columns.index(f)] for f in subset] for c in range(3)])
        assert np.allclose(after.means - before.means, expected)
        assert np.array_equal(after.covariance, before.covariance)
        assert np.array_equal(after.class_counts, before.class_counts)


def test_the_tracker_state_survives_the_model_document_and_a_snapshot(
    calibration: Recording,
) -> None:
    gains = np.array([1.0, 1.0, 1.0, 1.0, 0.3, 0.3, 0.3, 1.0])
    features, _ = session(np.random.default_rng(6), 4000, gains)
    model = train("tracking-dssm", calibration, seed=3)
    standardised = model.standardiser.transform(features)
    aligner, tracker = model.new_aligner(), model.new_tracker()
    stream = DeviceStream(model.ensemble, model.document.algorithm, aligner, tracker)
    for row in standardised[:2345]:
        stream.step(row)
    assert stream.mean_updates, "the drift must engage the tracker before the snapshot"
    snapshot = stream.to_dict()
    restored = DeviceStream.from_dict(
        snapshot, model.document.algorithm, model.new_aligner(), model.new_tracker()
    )
    for row in standardised[2345:]:
        a, b = stream.step(row), restored.step(row)
        assert a.command == b.command
        assert np.array_equal(a.ensemble, b.ensemble)
    # The restored stream makes every later update the original makes, at the same ticks.
    before = len(stream.mean_updates) - len(restored.mean_updates)
    assert [u.tick for u in restored.mean_updates] == [u.tick for u in stream.mean_updates[before:]]
    # The model document carries the tracker's state, and a tracker rebuilt from it serves
    # the same offset.
    assert tracker is not None
    next_model = model.with_update(
        stream.inference.ensemble,
        oracle_updates=0,
        shift=0,
        realignments=0,
        tracking=tracking_document(tracker),
    )
    reread = model_from_dict(next_model.document.model_dump(mode="json"))
    rebuilt = reread.new_tracker()
    assert rebuilt is not None
    assert np.array_equal(rebuilt.served, tracker.served)
    assert np.array_equal(rebuilt.means, tracker.means)
    assert rebuilt.fit_gain == tracker.fit_gain


def test_documents_refuse_a_tracking_block_on_another_method(calibration: Recording) -> None:
    tracked = train("tracking-dssm", calibration, seed=3).document.model_dump(mode="json")
    assert tracked["format_version"] == 3
    other = dict(tracked, method="aligned-dssm")
    with pytest.raises(Exception, match="tracking block goes with method tracking-dssm"):
        model_from_dict(other)
    without = dict(tracked, tracking=None)
    with pytest.raises(Exception, match="tracking block"):
        model_from_dict(without)
    assert isinstance(model_from_dict(tracked), Model)


def test_a_damaged_tracker_state_is_refused_by_name(calibration: Recording) -> None:
    model = train("tracking-dssm", calibration, seed=3)
    tracker = model.new_tracker()
    assert isinstance(tracker, ClassTracker)
    state = tracker.to_dict()
    state["means"] = [[0.0] * 8] * 2
    with pytest.raises(InvalidInputError, match="'means'"):
        tracker.restore(state)
    state = tracker.to_dict()
    state["served"] = [[float("nan")] * 8] * 3
    with pytest.raises(InvalidInputError, match="'served'"):
        tracker.restore(state)
