"""Settings of the motor bridge: command line, ``ORTHOSIS_MOTOR_BRIDGE_*`` environment
variables, a ``--settings-file`` (dotenv), then these defaults."""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from orthosis_services.bus.service_settings import StreamServiceSettings, environment_only


class MotorBridgeSettings(StreamServiceSettings):
    model_config = SettingsConfigDict(env_prefix="ORTHOSIS_MOTOR_BRIDGE_")

    model_version: int | None = Field(
        None, ge=0,
        description="model version accepted from start (later ones come from keys.model "
        "announcements)",
    )  # fmt: skip
    watchdog_timeout_ms: float = Field(
        100.0, gt=0.0, le=10_000.0,
        description="hold the motor when no fresh intent for this long, wall or sensor time",
    )  # fmt: skip
    calibration_lapse_s: float = Field(
        2.0, gt=0.0, le=60.0,
        description="end a calibration whose motor commands stopped for this long, holding",
    )  # fmt: skip
    state_rate_hz: float = Field(100.0, gt=0.0, le=1_000.0, description="motor state rate")
    query_model: bool = Field(
        True,
        description="ask the keys.model queryables for their versions at start-up and when an "
        "intent of a not yet announced version arrives",
    )
    # Limits of the hardware, set once per installation (environment or settings file): no
    # flag, so that the command line of one session cannot widen them.
    min_position_counts: float = Field(
        -200.0, description="lowest motor position", json_schema_extra=environment_only()
    )
    max_position_counts: float = Field(
        5_600.0, description="highest motor position", json_schema_extra=environment_only()
    )
    max_speed_counts_per_s: float = Field(
        6_000.0, gt=0.0, description="motor speed limit", json_schema_extra=environment_only()
    )
