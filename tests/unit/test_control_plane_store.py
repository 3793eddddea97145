"""The control plane's SQLite store on a real file: schema versioning, config and audit in one
transaction, snapshots validated on load with clear errors for every kind of damage."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest

from orthosis.algorithm.algorithm_config import Thresholds
from orthosis.algorithm.methods import train
from orthosis.algorithm.threshold_suggestion import suggest_thresholds
from orthosis.model.model_file import Model
from orthosis.sim.simulated_subject import calibration_recording
from orthosis.wire.messages import DeviceConfig
from orthosis_services.control_plane.errors import CorruptSnapshotError, SnapshotNotFoundError
from orthosis_services.control_plane.store import (
    SCHEMA_VERSION,
    AuditEntry,
    DatabaseVersionError,
    Store,
)


@pytest.fixture(scope="module")
def model() -> Model:
    return train("dssm-partial", calibration_recording(0), seed=0)


def audit(action: str, before: object = None, after: object = None) -> AuditEntry:
    return AuditEntry("alice", "therapist", "d1", action, before, after)


def test_the_schema_is_created_versioned_and_kept_across_opens(tmp_path: Path) -> None:
    path = tmp_path / "cp.sqlite3"
    Store(path).close()
    with sqlite3.connect(path) as connection:
        assert connection.execute("PRAGMA user_version").fetchone() == (SCHEMA_VERSION,)
        assert connection.execute("PRAGMA journal_mode").fetchone() == ("wal",)
    config = DeviceConfig(device="d1", config_version=3, thresholds=Thresholds(relax=0.7))
    store = Store(path)
    store.save_config(config, audit("set_thresholds", {"v": 2}, {"v": 3}))
    store.close()
    reopened = Store(path)
    assert reopened.config("d1") == config
    assert reopened.configured_devices() == ["d1"]
    [entry] = reopened.audit_entries()
    assert (entry.who, entry.action, entry.before, entry.after) == (
        "alice", "set_thresholds", {"v": 2}, {"v": 3},
    )  # fmt: skip
    reopened.close()


def test_a_database_from_a_newer_version_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "future.sqlite3"
    with sqlite3.connect(path) as connection:
        connection.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    with pytest.raises(DatabaseVersionError, match="newer than this control plane"):
        Store(path)


def test_snapshots_round_trip_and_deletion_is_audited(tmp_path: Path, model: Model) -> None:
    store = Store(tmp_path / "cp.sqlite3")
    row = store.add_snapshot(
        "d1", model, name="n", note="", created_by="alice", automatic=False,
        audit=audit("snapshot_saved", None, {"name": "n"}),
    )  # fmt: skip
    assert store.snapshot_model(row.id).document == model.document
    assert [s.id for s in store.snapshots("d1")] == [row.id]
    assert store.snapshots("d2") == []
    store.delete_snapshot(row.id, audit("snapshot_deleted", {"id": row.id}, None))
    with pytest.raises(SnapshotNotFoundError, match=f"no snapshot {row.id}"):
        store.snapshot_model(row.id)
    actions = [(e.action, e.after) for e in store.audit_entries(device="d1")]
    assert actions == [("snapshot_saved", {"name": "n", "id": row.id}), ("snapshot_deleted", None)]
    store.close()


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda data: "{not json", "model data is not JSON"),
        (lambda data: json.dumps({"model": {}}), "lacks its format version"),
        (lambda data: json.dumps({"format_version": 1}), "holds no model document"),
        (
            lambda data: json.dumps(
                {**json.loads(data), "model": {**json.loads(data)["model"], "format_version": 99}}
            ),
            "model format version 99 is not supported",
        ),
        (
            lambda data: json.dumps(
                {**json.loads(data), "model": {**json.loads(data)["model"], "learners": []}}
            ),
            "stored model is invalid",
        ),
    ],
)
def test_damaged_model_data_is_refused_with_a_clear_error(
    tmp_path: Path, model: Model, damage: object, message: str
) -> None:
    path = tmp_path / "cp.sqlite3"
    store = Store(path)
    row = store.add_snapshot(
        "d1", model, name="n", note="", created_by="a", automatic=True, audit=None
    )
    with sqlite3.connect(path) as connection:
        (data,) = connection.execute("SELECT model FROM snapshot").fetchone()
        assert callable(damage)
        connection.execute("UPDATE snapshot SET model = ?", (damage(data),))
    with pytest.raises(CorruptSnapshotError, match=message):
        store.snapshot_model(row.id)
    assert store.snapshot(row.id).name == "n"  # the metadata is still readable
    store.close()


def test_an_unknown_stored_format_version_is_refused(tmp_path: Path, model: Model) -> None:
    path = tmp_path / "cp.sqlite3"
    store = Store(path)
    row = store.add_snapshot(
        "d1", model, name="n", note="", created_by="a", automatic=True, audit=None
    )
    with sqlite3.connect(path) as connection:
        connection.execute("UPDATE snapshot SET format_version = 7")
    with pytest.raises(CorruptSnapshotError, match="stored format version 7 is not supported"):
        store.snapshot_model(row.id)
    store.close()


def test_the_newest_audited_entry_of_some_actions_per_device(tmp_path: Path) -> None:
    # The therapists' override continues its seq from here after a restart.
    store = Store(tmp_path / "cp.sqlite3")
    assert store.latest_audited(("override_pressed", "override_released")) == {}
    for device, action, seq in [
        ("d1", "override_pressed", 1), ("d1", "override_released", 2),
        ("d2", "override_pressed", 1), ("d1", "set_thresholds", 99),
    ]:  # fmt: skip
        store.audit(AuditEntry("alice", "therapist", device, action, None, {"seq": seq}))
    latest = store.latest_audited(("override_pressed", "override_released"))
    assert {device: (row.action, row.after) for device, row in latest.items()} == {
        "d1": ("override_released", {"seq": 2}),
        "d2": ("override_pressed", {"seq": 1}),
    }
    [(device, row)] = store.latest_audited(("set_thresholds",)).items()
    assert (device, row.after, row.who) == ("d1", {"seq": 99}, "alice")
    assert row.id == 4
    store.close()


def test_threshold_suggestions_are_kept_newest_first_across_opens(tmp_path: Path) -> None:
    path = tmp_path / "cp.sqlite3"
    recording = calibration_recording(0)
    first = suggest_thresholds("se-partial", recording)
    second = suggest_thresholds("dssm-partial", recording, seed=2)
    store = Store(path)
    assert store.latest_threshold_suggestion("d1") is None
    store.add_threshold_suggestion("d1", "cal-a", 1, first)
    stored = store.add_threshold_suggestion("d1", "cal-b", 2, second)
    store.add_threshold_suggestion("d2", "cal-c", 3, first)
    store.close()
    reopened = Store(path)
    latest = reopened.latest_threshold_suggestion("d1")
    assert latest == stored
    assert latest is not None
    assert (latest.calibration_id, latest.snapshot_id, latest.suggestion) == ("cal-b", 2, second)
    with sqlite3.connect(path) as connection:
        connection.execute("UPDATE threshold_suggestion SET document = '{}' WHERE device = 'd2'")
    with pytest.raises(CorruptSnapshotError, match="threshold suggestion 3 of device 'd2'"):
        reopened.latest_threshold_suggestion("d2")
    reopened.close()
