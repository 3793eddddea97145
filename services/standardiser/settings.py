"""Settings of the standardiser: command line, ``ORTHOSIS_STANDARDISER_*`` environment
variables, a ``--settings-file`` (dotenv), then these defaults."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from orthosis.features.feature_stage import DEFAULT_ENVELOPE_WINDOW_SAMPLES
from orthosis_services.bus.service_settings import StreamServiceSettings, cli_flag


class StandardiserSettings(StreamServiceSettings):
    model_config = SettingsConfigDict(env_prefix="ORTHOSIS_STANDARDISER_")

    model: Path = Field(
        description="model file (orthosis train -o); later ones come announced on keys.model",
        json_schema_extra=cli_flag(metavar="PATH"),
    )
    emg_kind: Literal["auto", "envelope", "raw"] = Field(
        "auto", description="EMG kind expected (auto: the kind of the device's first EMG sample)"
    )
    envelope_window_samples: int = Field(
        DEFAULT_ENVELOPE_WINDOW_SAMPLES,
        ge=1,
        le=100_000,
        description="raw EMG: samples (at 200 Hz) in the mean-absolute-value envelope",
    )
    max_time_jump_s: float = Field(
        10.0, gt=0.0, description="reject samples this far ahead of the device's newest"
    )
    alignment_lateness_ms: float = Field(
        100.0,
        gt=0.0,
        description="how much sensor time a silent modality may hold the others back",
    )
    query_model: bool = Field(
        True, description="query keys.model for the current model at start-up"
    )
