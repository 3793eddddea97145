"""Settings of the motor bridge: command line, ``ORTHOSIS_MOTOR_BRIDGE_*`` environment
variables, a ``--settings-file`` (dotenv), then these defaults."""

from __future__ import annotations

from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from orthosis_services.bus.device_settings import DeviceIds


class MotorBridgeSettings(BaseSettings):
    model_config = SettingsConfigDict(
        # "ignore": a shared settings file holds other services' settings too; misspelt
        # ORTHOSIS_MOTOR_BRIDGE_* names are refused by bus.settings_from_args.
        env_prefix="ORTHOSIS_MOTOR_BRIDGE_",
        extra="ignore",
        frozen=True,
    )

    devices: DeviceIds
    model_version: int | None = Field(
        None, ge=0, description="model version accepted from start, before any announcement"
    )
    watchdog_timeout_ms: float = Field(100.0, gt=0.0, le=10_000.0)
    calibration_lapse_s: float = Field(
        2.0, gt=0.0, le=60.0,
        description="a calibration whose commands stop for this long ends (motor held)",
    )  # fmt: skip
    state_rate_hz: float = Field(100.0, gt=0.0, le=1_000.0)
    event_interval_s: float = Field(
        1.0, gt=0.0, description="at most one rejection event per device, topic and reason"
    )
    resync_after_s: float = Field(
        1.0, gt=0.0, description="silence after which a stream may restart its numbering"
    )
    query_model: bool = Field(
        True,
        description="ask the model queryables for their versions at start-up and when an "
        "intent of a not yet announced version is held",
    )
    min_position_counts: float = -200.0
    max_position_counts: float = 5_600.0
    max_speed_counts_per_s: float = Field(6_000.0, gt=0.0)
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
