"""Settings of the control plane: command line, ``ORTHOSIS_CONTROL_PLANE_*`` environment
variables, a ``--settings-file`` (dotenv), then these defaults."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import AfterValidator, BeforeValidator, Field, model_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from orthosis_services.bus.device_settings import check_devices, split_comma_list
from orthosis_services.bus.service_settings import ServiceSettings, cli_flag, environment_only

CommaList = Annotated[list[str], NoDecode, BeforeValidator(split_comma_list)]


class ControlPlaneSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="ORTHOSIS_CONTROL_PLANE_")

    host: str = Field(
        "127.0.0.1",
        description="address to bind; loopback unless deliberately",
        json_schema_extra=cli_flag(metavar="ADDRESS"),
    )
    port: int = Field(
        8000, ge=0, le=65535, description="HTTP port (0: any free port)",
        json_schema_extra=cli_flag(metavar="PORT"),
    )  # fmt: skip
    tls_certificate: Path | None = Field(
        None,
        description="PEM certificate (chain) to serve HTTPS with; with --tls-key",
        json_schema_extra=cli_flag(metavar="FILE"),
    )
    tls_key: Path | None = Field(
        None,
        description="PEM private key of --tls-certificate",
        json_schema_extra=cli_flag(metavar="FILE"),
    )
    database: Path = Field(
        Path("control-plane.sqlite3"),
        description="SQLite file of config, snapshots and audit log",
        json_schema_extra=cli_flag(metavar="FILE"),
    )
    tokens_file: Path | None = Field(
        None,
        description="'role name token' per line (role: therapist or monitor)",
        json_schema_extra=cli_flag(metavar="FILE"),
    )
    # Secrets, never on a command line that every user of the machine can read.
    tokens: CommaList = Field(
        default_factory=list,
        description="'role:name:token' entries, comma-separated",
        json_schema_extra=environment_only(),
    )
    development: bool = Field(
        False,
        description="accept weak or missing tokens (a therapist token is generated if none); "
        "never in a clinic",
    )
    devices: Annotated[CommaList, AfterValidator(check_devices)] = Field(
        default_factory=list,
        description="device known before it is seen on the bus",
        json_schema_extra=cli_flag("--device", metavar="ID"),
    )
    cors_origins: CommaList = Field(
        default_factory=list,
        description="origin allowed by CORS (none: CORS off)",
        json_schema_extra=cli_flag("--cors-origin", metavar="ORIGIN"),
    )
    ack_timeout_s: float = Field(
        5.0, gt=0.0, le=120.0, description="longest wait for inference to confirm a change"
    )
    snapshot_every_updates: int = Field(
        0, ge=0, description="automatic snapshot every N oracle updates of a device (0: off)"
    )
    max_body_bytes: int = Field(
        1_048_576, ge=1024, description="largest request body accepted (larger: 413, unread)",
        json_schema_extra=environment_only(),
    )  # fmt: skip
    rate_window_s: float = Field(
        2.0, gt=0.0, le=60.0, description="window of the message rates in the device status",
        json_schema_extra=environment_only(),
    )  # fmt: skip

    @model_validator(mode="after")
    def _tls_certificate_and_key_together(self) -> ControlPlaneSettings:
        if (self.tls_certificate is None) != (self.tls_key is None):
            raise ValueError("--tls-certificate and --tls-key go together (HTTPS needs both)")
        return self

    @property
    def scheme(self) -> str:
        return "http" if self.tls_certificate is None else "https"
