"""Settings of the inference service: command line, ``ORTHOSIS_INFERENCE_*`` environment
variables, a ``--settings-file`` (dotenv), then these defaults."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from orthosis.keys import check_device_id
from orthosis_services.bus.model_source import check_model_paths, parse_device_models


class InferenceSettings(BaseSettings):
    model_config = SettingsConfigDict(
        # "ignore": a shared settings file holds other services' settings too; misspelt
        # ORTHOSIS_INFERENCE_* names are refused by bus.settings_from_args.
        env_prefix="ORTHOSIS_INFERENCE_",
        extra="ignore",
        frozen=True,
    )

    devices: Annotated[list[str], NoDecode, Field(min_length=1)]
    model: Path | None = Field(None, description="model file of every device without its own")
    device_models: Annotated[dict[str, Path], NoDecode] = Field(
        default_factory=dict, description="per-device model files, e.g. d1=a.json,d2=b.json"
    )
    oracle_wait_ms: float = Field(
        5.0, gt=0.0, le=60_000.0, description="longest wait for the oracle before a tick (live)"
    )
    lockstep: bool = Field(False, description="wait for the oracle without bound (replay)")
    model_query_attempts: int = Field(
        5, ge=0, le=100, description="start-up queries of keys.model for a newer model (0: none)"
    )
    query_config: bool = Field(True, description="ask keys.config for the current config")
    event_interval_s: float = Field(
        1.0, gt=0.0, description="at most one rejection event per device, topic and reason"
    )
    resync_after_s: float = Field(
        1.0, gt=0.0, description="silence after which a stream may restart its numbering"
    )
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

    @field_validator("device_models", mode="before")
    @classmethod
    def _parse_device_models(cls, value: Any) -> Any:
        return parse_device_models(value)

    @model_validator(mode="after")
    def _every_device_has_a_model(self) -> InferenceSettings:
        check_model_paths(self.devices, self.model, self.device_models)
        return self
