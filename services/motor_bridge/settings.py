"""Settings of the motor bridge: command line, ``ORTHOSIS_MOTOR_BRIDGE_*`` environment
variables, a ``--settings-file`` (dotenv), then these defaults."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from orthosis_services.bus.device_settings import split_comma_list
from orthosis_services.bus.service_settings import (
    StreamServiceSettings,
    cli_flag,
    environment_only,
)

_MOTOR = cli_flag(group="motor")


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
    motor: Literal["simulated", "serial"] = Field(
        "simulated",
        description="the motor driven: simulated in process, or the orthosis on a serial port",
        json_schema_extra=_MOTOR,
    )
    ports: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="serial: the orthosis's port (or pty), one per device",
        json_schema_extra=cli_flag("--port", metavar="PATH", group="motor"),
    )
    baud: int = Field(
        115_200, gt=0, description="serial: line speed",
        json_schema_extra=cli_flag(metavar="BAUD", group="motor"),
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

    @field_validator("ports", mode="before")
    @classmethod
    def _split_ports(cls, value: Any) -> Any:
        return split_comma_list(value)

    @model_validator(mode="after")
    def _ports_for_serial(self) -> MotorBridgeSettings:
        if self.motor == "serial" and len(self.ports) != len(self.devices):
            raise ValueError(f"motor serial needs one --port per device ({len(self.devices)})")
        if self.motor != "serial" and self.ports:
            raise ValueError("--port is only for motor serial")
        return self
