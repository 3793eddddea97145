"""``/devices/{device}/snapshots`` and ``/snapshots/{id}``: save, list, fetch, compare,
restore and delete model snapshots."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from orthosis_services.control_plane.api_models import (
    RestoreResult,
    SnapshotComparison,
    SnapshotCreate,
    SnapshotDetail,
    SnapshotView,
)
from orthosis_services.control_plane.auth import (
    READ_ERRORS,
    WRITE_ERRORS,
    ReaderDep,
    TherapistDep,
    error_responses,
)
from orthosis_services.control_plane.pipeline_link import PipelineLink
from orthosis_services.control_plane.snapshots import Snapshots, view_of
from orthosis_services.control_plane.store import Store

SnapshotId = Annotated[int, Path(ge=1, le=2**62, description="snapshot id")]


def snapshots_router(link: PipelineLink, snapshots: Snapshots, store: Store) -> APIRouter:
    router = APIRouter(tags=["snapshots"])
    not_found = error_responses(404)

    @router.get(
        "/devices/{device}/snapshots",
        summary="The device's snapshots, oldest first",
        responses={**READ_ERRORS, **not_found},
    )
    def list_snapshots(device: str, _who: ReaderDep) -> list[SnapshotView]:
        return [view_of(row) for row in store.snapshots(link.check_device(device))]

    @router.post(
        "/devices/{device}/snapshots",
        status_code=201,
        summary="Save the model the device runs now (pulled from its services)",
        responses={**WRITE_ERRORS, **error_responses(404, 502)},
    )
    def save_snapshot(device: str, body: SnapshotCreate, who: TherapistDep) -> SnapshotView:
        return view_of(snapshots.save(link.check_device(device), body.name, body.note, who))

    @router.get(
        "/snapshots/{snapshot_id}",
        summary="One snapshot with its model document",
        responses={**READ_ERRORS, **error_responses(404, 409)},
    )
    def get_snapshot(_who: ReaderDep, snapshot_id: SnapshotId) -> SnapshotDetail:
        row = store.snapshot(snapshot_id)
        model = store.snapshot_model(snapshot_id)
        return SnapshotDetail(**vars(row), model=model.document.model_dump(mode="json"))

    @router.get(
        "/snapshots/{snapshot_id}/compare/{other_id}",
        summary="Versions, update counts and per-class means drift from one snapshot to another",
        responses={**READ_ERRORS, **error_responses(404, 409)},
    )
    def compare_snapshots(
        _who: ReaderDep, snapshot_id: SnapshotId, other_id: SnapshotId
    ) -> SnapshotComparison:
        return snapshots.compare(snapshot_id, other_id)

    @router.post(
        "/snapshots/{snapshot_id}/restore",
        summary="Deploy the snapshot's model; answered with the version inference adopted",
        responses={**WRITE_ERRORS, **error_responses(404, 409, 502, 504)},
    )
    def restore_snapshot(who: TherapistDep, snapshot_id: SnapshotId) -> RestoreResult:
        return snapshots.restore(snapshot_id, who)

    @router.delete(
        "/snapshots/{snapshot_id}",
        summary="Delete a snapshot (audited)",
        responses={**WRITE_ERRORS, **not_found},
    )
    def delete_snapshot(who: TherapistDep, snapshot_id: SnapshotId) -> SnapshotView:
        return view_of(snapshots.delete(snapshot_id, who))

    return router
