"""``/devices/{device}/config``, ``/thresholds``, ``/oracle``: read and change a device's
config; a change is answered once inference has applied it."""

from __future__ import annotations

from fastapi import APIRouter

from orthosis.algorithm.algorithm_config import OracleSettings, Thresholds
from orthosis_services.control_plane.api_models import ConfigApplied, ConfigView
from orthosis_services.control_plane.auth import (
    READ_ERRORS,
    WRITE_ERRORS,
    ReaderDep,
    TherapistDep,
    error_responses,
)
from orthosis_services.control_plane.config_changes import ConfigChanges
from orthosis_services.control_plane.pipeline_link import PipelineLink

_CHANGE_ERRORS = {**WRITE_ERRORS, **error_responses(404, 409, 504)}


def config_router(link: PipelineLink, changes: ConfigChanges) -> APIRouter:
    router = APIRouter(tags=["config"])

    @router.get(
        "/devices/{device}/config",
        summary="Thresholds and oracle settings, with the version inference runs",
        responses={**READ_ERRORS, **error_responses(404)},
    )
    def get_config(device: str, _who: ReaderDep) -> ConfigView:
        return changes.view(link.check_device(device))

    @router.put(
        "/devices/{device}/thresholds",
        summary="Change L^R, L^O, L^C (each 0..1); answered once inference applied them",
        responses=_CHANGE_ERRORS,
    )
    def put_thresholds(device: str, thresholds: Thresholds, who: TherapistDep) -> ConfigApplied:
        return changes.set_thresholds(link.check_device(device), thresholds, who)

    @router.put(
        "/devices/{device}/oracle",
        summary="Advanced: change the oracle settings; answered once inference applied them",
        responses=_CHANGE_ERRORS,
    )
    def put_oracle(device: str, oracle: OracleSettings, who: TherapistDep) -> ConfigApplied:
        return changes.set_oracle(link.check_device(device), oracle, who)

    return router
