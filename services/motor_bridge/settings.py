"""Settings of the motor bridge: command line, ``ORTHOSIS_MOTOR_BRIDGE_*`` environment
variables, a ``--settings-file`` (dotenv), then these defaults."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from orthosis.keys import check_device_id


class MotorBridgeSettings(BaseSettings):
    model_config = SettingsConfigDict(
        # "ignore": a shared settings file holds other services' settings too; misspelt
        # ORTHOSIS_MOTOR_BRIDGE_* names are refused by bus.settings_from_args.
        env_prefix="ORTHOSIS_MOTOR_BRIDGE_",
        extra="ignore",
        frozen=True,
    )

    devices: Annotated[list[str], NoDecode, Field(min_length=1)]
    model_version: int | None = Field(
        None, ge=0, description="model version accepted from start, before any announcement"
    )
    watchdog_timeout_ms: float = Field(100.0, gt=0.0, le=10_000.0)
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

    @field_validator("devices", mode="before")
    @classmethod
    def _split_devices(cls, value: Any) -> Any:
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @field_validator("devices")
    @classmethod
    def _check_devices(cls, value: list[str]) -> list[str]:
        for device in value:
            check_device_id(device)
        duplicates = sorted({device for device in value if value.count(device) > 1})
        if duplicates:
            raise ValueError(f"devices given more than once: {duplicates}")
        return value
