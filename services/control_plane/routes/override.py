"""``/devices/{device}/override``: the therapists' emergency override ("hold to open"), and
its state as this control plane last published it."""

from __future__ import annotations

from fastapi import APIRouter

from orthosis_services.control_plane.api_models import OverrideRequest, OverrideView
from orthosis_services.control_plane.auth import (
    READ_ERRORS,
    WRITE_ERRORS,
    ReaderDep,
    TherapistDep,
    error_responses,
)
from orthosis_services.control_plane.pipeline_link import PipelineLink
from orthosis_services.control_plane.therapist_override import TherapistOverrides


def override_router(link: PipelineLink, overrides: TherapistOverrides) -> APIRouter:
    router = APIRouter(tags=["override"])

    @router.put(
        "/devices/{device}/override",
        summary="Press (the hand opens, whatever the classifier says) or release the "
        "therapists' override; audited. Published at once, not confirmed: the motor "
        "commands show it",
        responses={**WRITE_ERRORS, **error_responses(404, 502)},
    )
    def put_override(device: str, request: OverrideRequest, who: TherapistDep) -> OverrideView:
        return overrides.set(link.check_device(device), request.pressed, who)

    @router.get(
        "/devices/{device}/override",
        summary="The therapists' override as last published (the device's button not included)",
        responses={**READ_ERRORS, **error_responses(404)},
    )
    def get_override(device: str, _who: ReaderDep) -> OverrideView:
        return overrides.view(link.check_device(device))

    return router
