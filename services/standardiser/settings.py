"""Settings of the standardiser: command line, ``ORTHOSIS_STANDARDISER_*`` environment
variables, a ``--settings-file`` (dotenv), then these defaults."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from orthosis.features.feature_stage import DEFAULT_ENVELOPE_WINDOW_SAMPLES
from orthosis_services.bus.device_settings import DeviceIds


class StandardiserSettings(BaseSettings):
    model_config = SettingsConfigDict(
        # "ignore": one settings file may hold every service's settings; misspelt
        # ORTHOSIS_STANDARDISER_* names are refused by bus.settings_from_args.
        env_prefix="ORTHOSIS_STANDARDISER_",
        extra="ignore",
        frozen=True,
    )

    devices: DeviceIds
    model: Path = Field(description="model file (orthosis train -o); later ones come announced")
    emg_kind: Literal["auto", "envelope", "raw"] = Field(
        "auto", description="auto: the kind of the device's first EMG sample"
    )
    envelope_window_samples: int = Field(
        DEFAULT_ENVELOPE_WINDOW_SAMPLES, ge=1, le=100_000, description="raw EMG envelope window"
    )
    max_time_jump_s: float = Field(
        10.0, gt=0.0, description="reject samples this far ahead of the device's newest"
    )
    alignment_lateness_ms: float = Field(
        100.0, gt=0.0, description="sensor time a silent modality may hold the others back"
    )
    query_model: bool = Field(True, description="ask keys.model for the current model at start")
    event_interval_s: float = Field(1.0, gt=0.0)
    resync_after_s: float = Field(
        1.0, gt=0.0, description="silence after which a stream may restart its numbering"
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
