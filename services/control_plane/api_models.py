"""The JSON bodies of the HTTP API (requests and responses), as pydantic models, so that the
OpenAPI schema states exactly what goes in and comes out."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool

from orthosis.algorithm.algorithm_config import OracleSettings, Thresholds
from orthosis.algorithm.threshold_suggestion import ThresholdSuggestion

Watchdog = Literal["ok", "holding", "override", "calibration", "unknown"]
# Names, not the wire's integers: the page and scripts read them.
IntentName = Literal["relax", "open", "close"]
MotorCommandName = Literal["extend_tendon", "retract_tendon"]


class DeviceStatus(BaseModel):
    device: str
    online: bool = Field(description="some service of the device holds a liveliness token")
    services: list[str] = Field(description="services present for the device")
    model_version: int | None = Field(description="model version of the latest intent or model")
    oracle_updates: int | None
    intent: IntentName | None = Field(description="latest intent")
    motor_command: MotorCommandName | None = Field(description="latest motor command")
    config_version: int = Field(description="the current (stored) config version")
    applied_version: int | None = Field(description="config version inference last confirmed")
    rates_hz: dict[str, float] = Field(description="messages per second by topic, recent window")
    last_error: str | None = Field(description="the latest warning or error event")
    watchdog: Watchdog = Field(description="source of the latest motor command")
    therapist_override: bool = Field(
        False,
        description="the therapists' override is pressed (as this control plane last "
        "published it; the device's own button is not included)",
    )


class ConfigView(BaseModel):
    config_version: int = Field(description="0: nothing set yet, the model's own settings")
    applied_version: int | None = Field(description="config version inference last confirmed")
    thresholds: Thresholds
    oracle: OracleSettings


class ConfigApplied(BaseModel):
    """Answered only once inference confirmed the version."""

    config_version: int
    applied_version: int


class ThresholdSuggestionView(BaseModel):
    """The thresholds the device's latest calibration suggests. Advice only: a therapist
    applies them (or not) with ``PUT /devices/{device}/thresholds``."""

    device: str
    calibration_id: str
    snapshot_id: int = Field(description="the snapshot of the model the calibration trained")
    created_wall_ns: int = Field(description="when it was stored (ns since 1970)")
    thresholds: Thresholds = Field(description="the suggested L^R, L^O, L^C")
    how: ThresholdSuggestion = Field(
        description="how they were found: rule, folds, candidate grid with the cross-validated "
        "motor-command accuracy of each, and the accuracy at the default 0.5"
    )


SnapshotName = Annotated[str, Field(min_length=1, max_length=200)]


class SnapshotCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: SnapshotName
    note: Annotated[str, Field(max_length=4000)] = ""


class SnapshotView(BaseModel):
    id: int
    device: str
    name: str
    note: str
    created_wall_ns: int
    created_by: str
    automatic: bool
    model_version: int
    oracle_updates: int


class SnapshotDetail(SnapshotView):
    model: dict[str, Any] = Field(description="the model document (orthosis model format)")


class ClassDrift(BaseModel):
    intent: IntentName
    mean_shift: float = Field(description="Euclidean distance of the class means, averaged")
    max_shift: float = Field(description="largest distance of one learner's class means")


class SnapshotComparison(BaseModel):
    snapshot: SnapshotView
    other: SnapshotView
    model_version_difference: int = Field(description="other minus snapshot")
    oracle_updates_difference: int = Field(description="other minus snapshot")
    class_drift: list[ClassDrift] = Field(description="per-class means drift over learners")
    comparable: bool = Field(description="same features and learner subsets")
    reason: str | None = Field(description="why the means cannot be compared, if not")


class RestoreResult(BaseModel):
    model_version: int = Field(description="the version inference now runs")
    snapshot_id: int


class AuditView(BaseModel):
    id: int
    wall_time_ns: int
    who: str
    role: str
    device: str
    action: str
    before: Any
    after: Any


class StreamItem(BaseModel):
    """One ``intent`` event of the live stream."""

    tick: int
    sensor_time_ns: int
    probabilities: list[float] = Field(description="ensemble probabilities relax, open, close")
    intent: IntentName
    motor_command: MotorCommandName | None
    model_version: int
    config_version: int


class OverrideRequest(BaseModel):
    """The therapists' "hold to open". Strictly a JSON boolean: an emergency command is never
    guessed from ``"yes"``, ``1`` or ``"false"``."""

    model_config = ConfigDict(extra="forbid")

    pressed: StrictBool = Field(
        description="true: retract the tendon (the hand opens) whatever the classifier says; "
        "false: release (extend until the next fresh intent, then the classifier)"
    )


class OverrideView(BaseModel):
    """The therapists' override of a device, as this control plane last published it."""

    device: str
    pressed: bool
    seq: int | None = Field(
        description="the published Override's seq (counts the device's overrides, across "
        "restarts); null: not published since this control plane started"
    )
    wall_time_ns: int | None = Field(description="when it was published (ns since 1970)")
    by: str | None = Field(description="the therapist who published it")
    motor_bridge_online: bool = Field(
        description="a motor bridge serves the device (else the override reaches nothing)"
    )
