"""Settings of the inference service: command line, ``ORTHOSIS_INFERENCE_*`` environment
variables, a ``--settings-file`` (dotenv), then these defaults."""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from orthosis_services.bus.model_service_cli import ModelServiceSettings


class InferenceSettings(ModelServiceSettings):
    model_config = SettingsConfigDict(env_prefix="ORTHOSIS_INFERENCE_")

    oracle_wait_ms: float = Field(
        5.0,
        gt=0.0,
        le=60_000.0,
        description="longest wait for the oracle's status of the previous tick (live)",
    )
    lockstep: bool = Field(
        False, description="wait for the oracle without bound, for deterministic replay"
    )
