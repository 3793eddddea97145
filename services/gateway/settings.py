"""Settings of the gateway: command line, ``ORTHOSIS_GATEWAY_*`` environment variables, a
``--settings-file`` (dotenv), then these defaults."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from orthosis_services.bus.device_settings import check_devices, split_comma_list

SourceKind = Literal["simulated", "csv", "serial"]
Pacing = Literal["realtime", "asap", "lockstep"]


class GatewaySettings(BaseSettings):
    model_config = SettingsConfigDict(
        # "ignore": one settings file may hold every service's settings; misspelt
        # ORTHOSIS_GATEWAY_* names are refused by bus.settings_from_args.
        env_prefix="ORTHOSIS_GATEWAY_",
        extra="ignore",
        frozen=True,
    )

    devices: Annotated[list[str], NoDecode, Field(min_length=1)]
    source: SourceKind = "simulated"
    seed: int = Field(0, ge=0, description="simulated: device i is subject seed + i")
    script: Literal["free", "abbreviated"] = "free"
    follow_cues: bool = Field(
        False, description="simulated, free script: follow the calibration cues on the bus"
    )
    emg_kind: Literal["envelope", "raw"] = "envelope"
    duration_s: float | None = Field(
        None, gt=0.0, description="simulated: stop after this much sensor time"
    )
    recordings: Annotated[list[Path], NoDecode] = Field(
        default_factory=list, description="csv: one per device, or one for all"
    )
    ports: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="serial: one port per device"
    )
    baud: int = Field(115_200, gt=0)
    pacing: Pacing = "realtime"
    speed: float = Field(1.0, gt=0.0, le=1_000.0, description="realtime pacing: sensor s per s")
    lockstep_timeout_s: float = Field(10.0, gt=0.0)
    # Ticks in flight in lockstep (see pacing.py for why more than one is still exact); 1 is
    # the strict handshake, ~32 keeps every process busy without filling any queue.
    lockstep_window: int = Field(1, ge=1, le=1024)
    linger: bool = Field(False, description="keep running (and present) after a source ends")
    wait_for: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="services whose presence to await before streaming"
    )
    event_interval_s: float = Field(1.0, gt=0.0)
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"

    @field_validator("devices", "recordings", "ports", "wait_for", mode="before")
    @classmethod
    def _split_lists(cls, value: Any) -> Any:
        return split_comma_list(value)

    @field_validator("devices")
    @classmethod
    def _check_devices(cls, value: list[str]) -> list[str]:
        return check_devices(value)

    @model_validator(mode="after")
    def _source_inputs(self) -> GatewaySettings:
        n = len(self.devices)
        if self.source == "csv" and len(self.recordings) not in (1, n):
            raise ValueError(f"source csv needs one --recording, or one per device ({n})")
        if self.source == "serial" and len(self.ports) != n:
            raise ValueError(f"source serial needs one --port per device ({n})")
        if self.source == "serial" and self.pacing == "lockstep":
            raise ValueError("pacing lockstep cannot hold back a live serial device")
        if self.follow_cues and (self.source != "simulated" or self.script != "free"):
            raise ValueError("--follow-cues is only for source simulated with script free")
        if self.source != "csv" and self.recordings:
            raise ValueError("--recording is only for source csv")
        if self.source != "serial" and self.ports:
            raise ValueError("--port is only for source serial")
        return self

    def recording_of(self, index: int) -> Path:
        return self.recordings[index if len(self.recordings) > 1 else 0]
