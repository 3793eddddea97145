"""Settings of the control plane: command line, ``ORTHOSIS_CONTROL_PLANE_*`` environment
variables, a ``--settings-file`` (dotenv), then these defaults."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import AfterValidator, BeforeValidator, Field
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from orthosis_services.bus.device_settings import check_devices, split_comma_list


class ControlPlaneSettings(BaseSettings):
    model_config = SettingsConfigDict(
        # "ignore": a shared settings file holds other services' settings too; misspelt
        # ORTHOSIS_CONTROL_PLANE_* names are refused by bus.settings_from_args.
        env_prefix="ORTHOSIS_CONTROL_PLANE_",
        extra="ignore",
        frozen=True,
    )

    host: str = Field("127.0.0.1", description="address to bind; loopback unless deliberately")
    port: int = Field(8000, ge=0, le=65535, description="HTTP port (0: any free port)")
    database: Path = Field(
        Path("control-plane.sqlite3"), description="SQLite file: config, snapshots, audit log"
    )
    tokens_file: Path | None = Field(
        None, description="file of 'role name token' lines (role: therapist or monitor)"
    )
    # Secrets from the environment: "role:name:token" entries, comma-separated.
    tokens: Annotated[list[str], NoDecode, BeforeValidator(split_comma_list)] = []
    development: bool = Field(
        False, description="allow placeholder or missing tokens (never in a clinic)"
    )
    devices: Annotated[
        list[str], NoDecode, BeforeValidator(split_comma_list), AfterValidator(check_devices)
    ] = Field(default_factory=list, description="devices known even before they are seen")
    cors_origins: Annotated[list[str], NoDecode, BeforeValidator(split_comma_list)] = Field(
        default_factory=list, description="origins allowed by CORS (none: CORS off)"
    )
    ack_timeout_s: float = Field(
        5.0, gt=0.0, le=120.0, description="longest wait for the pipeline to confirm a change"
    )
    snapshot_every_updates: int = Field(
        0, ge=0, description="automatic snapshot every N oracle updates of a device (0: off)"
    )
    rate_window_s: float = Field(2.0, gt=0.0, le=60.0, description="window of message rates")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
