"""``/devices/{device}/thresholds/suggestion``: the thresholds the device's latest calibration
suggests and how they were found. Applying them is the therapist's ``PUT .../thresholds``."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from orthosis_services.control_plane.api_models import ThresholdSuggestionView
from orthosis_services.control_plane.auth import READ_ERRORS, ReaderDep, error_responses
from orthosis_services.control_plane.pipeline_link import PipelineLink
from orthosis_services.control_plane.store import Store


def threshold_suggestion_router(link: PipelineLink, store: Store) -> APIRouter:
    router = APIRouter(tags=["config"])

    @router.get(
        "/devices/{device}/thresholds/suggestion",
        summary="The thresholds suggested by the latest calibration, and how they were found",
        responses={**READ_ERRORS, **error_responses(404, 409)},
    )
    def get_threshold_suggestion(device: str, _who: ReaderDep) -> ThresholdSuggestionView:
        stored = store.latest_threshold_suggestion(link.check_device(device))
        if stored is None:
            raise HTTPException(
                404,
                f"device {device} has no calibration with a threshold suggestion yet: "
                f"calibrate it (POST /api/devices/{device}/calibration)",
            )
        return ThresholdSuggestionView(
            device=stored.device,
            calibration_id=stored.calibration_id,
            snapshot_id=stored.snapshot_id,
            created_wall_ns=stored.created_wall_ns,
            thresholds=stored.suggestion.thresholds,
            how=stored.suggestion,
        )

    return router
