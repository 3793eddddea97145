"""Model snapshots of a device: saved from the model its services serve, compared, restored
(announced as the next version and answered once inference adopted it), deleted, and taken
automatically every N oracle updates."""

from __future__ import annotations

import logging
import threading

import numpy as np

from orthosis.errors import InvalidInputError
from orthosis.intents import Intent
from orthosis.model.model_file import Model
from orthosis.model.model_lineage import incompatibility, model_of
from orthosis.wire.messages import ModelAnnouncement
from orthosis_services.control_plane.api_models import (
    ClassDrift,
    RestoreResult,
    SnapshotComparison,
    SnapshotView,
)
from orthosis_services.control_plane.auth import Principal
from orthosis_services.control_plane.device_status import intent_name
from orthosis_services.control_plane.errors import ChangeRejectedError, ModelUnavailableError
from orthosis_services.control_plane.pipeline_link import SERVICE, PipelineLink
from orthosis_services.control_plane.settings import ControlPlaneSettings
from orthosis_services.control_plane.store import AuditEntry, SnapshotRow, Store

logger = logging.getLogger(__name__)


def view_of(row: SnapshotRow) -> SnapshotView:
    return SnapshotView(**vars(row))


class Snapshots:
    """Snapshot operations; safe from any thread (model deployments are serialised)."""

    def __init__(self, store: Store, link: PipelineLink, settings: ControlPlaneSettings) -> None:
        self._store = store
        self._link = link
        self._settings = settings
        self._deploy_lock = threading.Lock()
        self._deployed: set[tuple[str, int]] = set()
        if settings.snapshot_every_updates > 0:
            link.add_model_listener(self._maybe_snapshot)

    # --- the plain blocking functions of CalibrationDeps --------------------------------------

    def audit(
        self, who: Principal, device: str, action: str, before: object, after: object
    ) -> None:
        self._store.audit(AuditEntry(who.name, who.role.value, device, action, before, after))

    def save_and_deploy(
        self, device: str, model: Model, name: str, note: str, who: Principal
    ) -> tuple[int, int]:
        """Store ``model`` as a snapshot, then deploy it as the next version; returns
        (snapshot id, model version now in force)."""
        row = self._store.add_snapshot(
            device, model, name=name, note=note, created_by=who.name, automatic=False,
            audit=AuditEntry(who.name, who.role.value, device, "snapshot_saved", None,
                             {"name": name, "model_version": model.version}),
        )  # fmt: skip
        # Inference itself judges the lineage here: a calibration may bring a new one.
        return row.id, self._deploy(row, model, who, check_lineage=False).model_version

    # --- the API --------------------------------------------------------------------------

    def save(self, device: str, name: str, note: str, who: Principal) -> SnapshotRow:
        model = self._current_model(device)
        return self._store.add_snapshot(
            device, model, name=name, note=note, created_by=who.name, automatic=False,
            audit=AuditEntry(who.name, who.role.value, device, "snapshot_saved", None,
                             {"name": name, "model_version": model.version}),
        )  # fmt: skip

    def compare(self, snapshot_id: int, other_id: int) -> SnapshotComparison:
        first, second = self._store.snapshot(snapshot_id), self._store.snapshot(other_id)
        a, b = self._store.snapshot_model(snapshot_id), self._store.snapshot_model(other_id)
        reason = None
        if a.feature_names != b.feature_names:
            reason = "the snapshots have different features"
        elif a.ensemble.subsets != b.ensemble.subsets:
            reason = "the snapshots have different learner feature subsets"
        drift = [] if reason is not None else class_drift(a, b)
        return SnapshotComparison(
            snapshot=view_of(first),
            other=view_of(second),
            model_version_difference=second.model_version - first.model_version,
            oracle_updates_difference=second.oracle_updates - first.oracle_updates,
            class_drift=drift,
            comparable=reason is None,
            reason=reason,
        )

    def restore(self, snapshot_id: int, who: Principal) -> RestoreResult:
        """Deploy the snapshot's model as the device's next version, refusing one that cannot
        replace the running model between ticks (another lineage)."""
        row = self._store.snapshot(snapshot_id)
        snapshot = self._store.snapshot_model(snapshot_id)  # refuses corrupt data clearly
        return self._deploy(row, snapshot, who, check_lineage=True)

    def _deploy(
        self, row: SnapshotRow, snapshot: Model, who: Principal, *, check_lineage: bool
    ) -> RestoreResult:
        device = row.device
        with self._deploy_lock:
            current = self._link.current_announcement(device)
            if check_lineage:
                reason = incompatibility(_valid_model(current), snapshot)
                if reason is not None:
                    raise ChangeRejectedError(
                        f"snapshot {row.id} cannot replace the running model of {device!r}: "
                        f"{reason}"
                    )
            version = current.model_version + 1
            restored = Model(snapshot.document.model_copy(update={"model_version": version}))
            self._deployed.add((device, version))
            adopted = self._link.deploy(device, restored, self._settings.ack_timeout_s)
            self.audit(
                who, device, "snapshot_restored",
                {"model_version": current.model_version, "oracle_updates": current.oracle_updates},
                {"snapshot_id": row.id, "model_version": adopted,
                 "oracle_updates": restored.document.oracle_updates},
            )  # fmt: skip
        return RestoreResult(model_version=adopted, snapshot_id=row.id)

    def delete(self, snapshot_id: int, who: Principal) -> SnapshotRow:
        row = self._store.snapshot(snapshot_id)
        return self._store.delete_snapshot(
            snapshot_id,
            AuditEntry(who.name, who.role.value, row.device, "snapshot_deleted",
                       {"id": row.id, "name": row.name, "model_version": row.model_version}, None),
        )  # fmt: skip

    # --- automatic snapshots ------------------------------------------------------------------

    def _maybe_snapshot(self, announcement: ModelAnnouncement) -> None:
        """Every N oracle updates (runs in the link's bus thread)."""
        every = self._settings.snapshot_every_updates
        device, updates = announcement.device, announcement.oracle_updates
        if (device, announcement.model_version) in self._deployed:
            return  # our own restore coming back, not an oracle update
        if updates == 0 or updates % every != 0:
            return
        model = model_of(announcement)
        self._store.add_snapshot(
            device, model, name=f"automatic after {updates} oracle updates",
            note=f"model version {model.version}", created_by=SERVICE, automatic=True,
            audit=None,
        )  # fmt: skip
        logger.info("%s: automatic snapshot of model version %d", device, model.version)

    def _current_model(self, device: str) -> Model:
        return _valid_model(self._link.current_announcement(device))


def _valid_model(announcement: ModelAnnouncement) -> Model:
    try:
        return model_of(announcement)
    except InvalidInputError as error:
        raise ModelUnavailableError(f"device {announcement.device!r}: {error}") from None


def class_drift(a: Model, b: Model) -> list[ClassDrift]:
    """Per class, how far the learners' class means moved from ``a`` to ``b`` (standardised
    feature units): mean and largest Euclidean distance over learners."""
    shifts = np.array(
        [
            np.linalg.norm(new.means - old.means, axis=1)
            for old, new in zip(a.ensemble.learners, b.ensemble.learners, strict=True)
        ]
    )  # (learners, classes)
    return [
        ClassDrift(
            intent=intent_name(intent),
            mean_shift=float(shifts[:, intent].mean()),
            max_shift=float(shifts[:, intent].max()),
        )
        for intent in Intent
    ]
