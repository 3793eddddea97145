"""What an announced model means to a service running another: ignored unless newer, refused
when invalid or of another lineage, else a switch (same lineage or recalibration); and the
motor bridge's window of accepted versions."""

from __future__ import annotations

import numpy as np
import pytest

from orthosis.algorithm.methods import train
from orthosis.errors import InvalidInputError
from orthosis.intents import Intent
from orthosis.model.model_file import Model
from orthosis.model.model_lineage import (
    AcceptedModelVersions,
    Ignored,
    IgnoreReason,
    ModelSwitch,
    Rejected,
    RejectReason,
    announcement_of,
    decide,
    model_fingerprint,
    model_of,
    newest_versions,
)
from orthosis.recording import Recording
from orthosis.wire.messages import ModelAnnouncement

NAMES = ("e1", "e2", "e3", "e4", "e5", "e6", "e7", "e8", "motor", "d_joint", "d_pressure")


def trained(seed: int, name: str, columns: int = 11, method: str = "dssm-partial") -> Model:
    rng = np.random.default_rng(seed)
    labels = np.repeat(np.array([int(i) for i in Intent], dtype=np.int8), 100)
    recording = Recording(
        name=name,
        tick_time_ns=np.arange(labels.shape[0], dtype=np.int64) * 10_000_000,
        features=rng.normal(size=(labels.shape[0], columns)) + labels[:, None],
        feature_names=NAMES[:columns],
        labels=labels,
    )
    return train(method, recording, seed=0)  # type: ignore[arg-type]


def versioned(model: Model, version: int) -> Model:
    return Model(model.document.model_copy(update={"model_version": version}))


@pytest.fixture(scope="module")
def running() -> Model:
    return trained(1, "first")


def test_an_older_or_equal_version_is_ignored_whatever_it_carries(running: Model) -> None:
    newer = versioned(
        running.with_update(running.ensemble, oracle_updates=1, shift=0, realignments=0), 5
    )
    at_five = versioned(running, 5)
    assert decide(at_five, announcement_of(newer, "d1")) == Ignored(IgnoreReason.SAME_VERSION, 5)
    older = versioned(trained(2, "calibration"), 4)
    assert decide(at_five, announcement_of(older, "d1")) == Ignored(IgnoreReason.OLDER_VERSION, 4)


def test_an_oracle_update_switches_within_the_lineage(running: Model) -> None:
    updated = running.with_update(running.ensemble, oracle_updates=1, shift=0, realignments=0)
    decision = decide(running, announcement_of(updated, "d1"))
    assert isinstance(decision, ModelSwitch)
    assert not decision.recalibration
    assert model_fingerprint(decision.model) == model_fingerprint(updated)


def test_a_newer_model_trained_afresh_is_a_recalibration(running: Model) -> None:
    calibrated = versioned(trained(2, "calibration"), running.version + 1)
    decision = decide(running, announcement_of(calibrated, "d1"))
    assert isinstance(decision, ModelSwitch)
    assert decision.recalibration


def test_other_features_or_an_other_method_are_refused_with_the_candidate(
    running: Model,
) -> None:
    for other in (trained(2, "emg only", columns=8), trained(2, "other", method="sm-partial")):
        decision = decide(running, announcement_of(versioned(other, 1), "d1"))
        assert isinstance(decision, Rejected)
        assert decision.reason is RejectReason.INCOMPATIBLE_MODEL
        assert decision.candidate is not None
        assert decision.candidate.feature_names == other.feature_names
        assert decision.text.startswith("model version 1: ")


def test_the_same_lineage_with_other_statistics_is_refused(running: Model) -> None:
    standardiser = running.document.standardiser.model_copy(
        update={"mean": [0.0] * len(running.feature_names)}
    )
    tampered = Model(
        running.document.model_copy(update={"standardiser": standardiser, "model_version": 1})
    )
    decision = decide(running, announcement_of(tampered, "d1"))
    assert isinstance(decision, Rejected)
    assert "standardisation" in decision.text


def test_an_invalid_document_or_a_version_that_disagrees_is_refused(running: Model) -> None:
    empty = ModelAnnouncement(
        device="d1", model_version=3, oracle_updates=0, sensor_time_ns=0, tick=0, model={}
    )
    decision = decide(running, empty)
    assert isinstance(decision, Rejected)
    assert decision.reason is RejectReason.INVALID_MODEL
    assert decision.candidate is None
    lying = announcement_of(running, "d1").model_copy(update={"model_version": 7})
    with pytest.raises(InvalidInputError, match="model_version 7"):
        model_of(lying)
    assert isinstance(decide(running, lying), Rejected)


def test_the_fingerprint_tells_two_models_of_one_version_apart(running: Model) -> None:
    other = versioned(trained(2, "calibration"), running.version)
    assert model_fingerprint(running) != model_fingerprint(other)
    assert model_fingerprint(running) == model_fingerprint(model_of(announcement_of(running, "d")))


def test_newest_versions_keeps_one_per_version_oldest_first(running: Model) -> None:
    announcements = [announcement_of(versioned(running, v), "d1") for v in (4, 2, 4, 3, 1)]
    assert [a.model_version for a in newest_versions(announcements, 2)] == [3, 4]
    assert newest_versions([], 2) == []


def test_accepted_versions_follow_announcements_in_order_and_reports_only_forward() -> None:
    versions = AcceptedModelVersions(3)
    assert versions.accepted == {3}
    assert versions.is_next(4)
    assert not versions.is_next(5)
    assert not versions.announced(3)  # the same again changes nothing
    assert versions.announced(5)
    assert versions.accepted == {3, 5}
    assert not versions.reported(4)  # older than the current: a lagging queryable
    assert versions.announced(4)  # announcements are taken as they come
    assert versions.accepted == {5, 4}
    assert versions.reported(6)
    assert versions.accepted == {4, 6}


def test_without_a_start_version_nothing_is_accepted_until_one_is_known() -> None:
    versions = AcceptedModelVersions()
    assert versions.accepted == frozenset()
    assert not versions.is_next(1)
    assert versions.reported(0)
    assert versions.accepted == {0}
