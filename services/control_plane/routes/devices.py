"""``/devices``: the devices seen on the bus and their status."""

from __future__ import annotations

from fastapi import APIRouter

from orthosis_services.control_plane.api_models import DeviceStatus
from orthosis_services.control_plane.auth import READ_ERRORS, ReaderDep, error_responses
from orthosis_services.control_plane.pipeline_link import PipelineLink
from orthosis_services.control_plane.store import Store
from orthosis_services.control_plane.therapist_override import TherapistOverrides


def devices_router(link: PipelineLink, store: Store, overrides: TherapistOverrides) -> APIRouter:
    router = APIRouter(tags=["devices"], responses=READ_ERRORS)

    def status(device: str) -> DeviceStatus:
        stored = store.config(device)
        status = link.board.status(device, 0 if stored is None else stored.config_version)
        # The board knows the bus; the override is this control plane's own state.
        return status.model_copy(update={"therapist_override": overrides.pressed(device)})

    @router.get("/devices", summary="Every device seen on the bus, with its status")
    def list_devices(_who: ReaderDep) -> list[DeviceStatus]:
        return [status(device) for device in link.devices()]

    @router.get("/devices/{device}", summary="One device's status", responses=error_responses(404))
    def get_device(device: str, _who: ReaderDep) -> DeviceStatus:
        return status(link.check_device(device))

    return router
