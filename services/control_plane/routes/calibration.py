"""``/devices/{device}/calibration``: start the calibration protocol for a device, follow its
progress (the cue in force, for the page to show the subject), cancel it."""

from __future__ import annotations

import time
from typing import Literal

from fastapi import APIRouter, HTTPException, status
from pydantic import BaseModel, ConfigDict, Field

from orthosis_services.control_plane.api_models import IntentName, MotorCommandName
from orthosis_services.control_plane.auth import (
    READ_ERRORS,
    WRITE_ERRORS,
    ReaderDep,
    TherapistDep,
    error_responses,
)
from orthosis_services.control_plane.calibration import CalibrationConflictError, Calibrations
from orthosis_services.control_plane.calibration_run import CalibrationStatus
from orthosis_services.control_plane.device_status import intent_name, motor_command_name

# The protocols of ``calibration.PROTOCOLS``, spelt out so that the OpenAPI schema lists them.
ProtocolName = Literal["abbreviated", "practice"]
StateName = Literal["idle", "running", "training", "done", "failed", "cancelled"]


class CalibrationRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    protocol: ProtocolName = Field(
        "abbreviated",
        description="abbreviated: the paper's condition 3 (about 45 s, motor on); practice: "
        "one short cycle of it (about 12 s)",
    )


class CalibrationView(BaseModel):
    state: StateName
    calibration_id: str | None
    protocol: str | None
    started_by: str | None
    step: int = Field(description="cues given so far (the cue in force is step - 1)")
    steps: int
    cue: str | None = Field(description="the text shown to the subject now")
    instruction: IntentName | None
    motor_command: MotorCommandName | None = Field(description="the protocol's motor command")
    cue_started_ns: int | None = Field(description="wall clock (ns since 1970) of the cue")
    cue_duration_ns: int | None
    cue_remaining_s: float | None = Field(description="until the next cue, at this answer")
    progress: float = Field(ge=0.0, le=1.0, description="fraction of the protocol's time")
    snapshot_id: int | None = Field(description="the snapshot of the trained model, when done")
    model_version: int | None = Field(description="the deployed model version, when done")
    error: str | None


def view_of(status_: CalibrationStatus) -> CalibrationView:
    remaining = None
    if status_.cue_started_ns is not None and status_.cue_duration_ns is not None:
        left_ns = status_.cue_started_ns + status_.cue_duration_ns - time.time_ns()
        remaining = round(max(left_ns, 0) / 1e9, 2) if status_.cue is not None else None
    return CalibrationView(
        state=status_.state.value,
        calibration_id=status_.calibration_id,
        protocol=status_.protocol,
        started_by=status_.started_by,
        step=status_.step,
        steps=status_.steps,
        cue=status_.cue,
        instruction=None if status_.instruction is None else intent_name(status_.instruction),
        motor_command=(
            None if status_.motor_command is None else motor_command_name(status_.motor_command)
        ),
        cue_started_ns=status_.cue_started_ns,
        cue_duration_ns=status_.cue_duration_ns,
        cue_remaining_s=remaining,
        progress=status_.progress,
        snapshot_id=status_.snapshot_id,
        model_version=status_.model_version,
        error=status_.error,
    )


def calibration_router(calibrations: Calibrations) -> APIRouter:
    """The routes of ``calibrations`` (built and closed by the app, with its lifespan)."""
    router = APIRouter(tags=["calibration"])

    def conflict(error: CalibrationConflictError) -> HTTPException:
        return HTTPException(status.HTTP_409_CONFLICT, detail=str(error))

    @router.post(
        "/devices/{device}/calibration",
        summary="Start a calibration protocol (cues, motor, recording; trains and deploys)",
        status_code=status.HTTP_202_ACCEPTED,
        responses={**WRITE_ERRORS, **error_responses(404, 409)},
    )
    def start(device: str, request: CalibrationRequest, who: TherapistDep) -> CalibrationView:
        try:
            return view_of(calibrations.start(device, request.protocol, who))
        except CalibrationConflictError as error:
            raise conflict(error) from None

    @router.get(
        "/devices/{device}/calibration",
        summary="The device's calibration: state, step, the cue in force, progress, result",
        responses={**READ_ERRORS, **error_responses(404)},
    )
    def get(device: str, _who: ReaderDep) -> CalibrationView:
        return view_of(calibrations.status(device))

    @router.delete(
        "/devices/{device}/calibration",
        summary="Cancel the running calibration: motor held, nothing deployed",
        responses={**WRITE_ERRORS, **error_responses(404, 409)},
    )
    def cancel(device: str, who: TherapistDep) -> CalibrationView:
        try:
            return view_of(calibrations.cancel(device, who))
        except CalibrationConflictError as error:
            raise conflict(error) from None

    return router
