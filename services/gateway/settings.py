"""Settings of the gateway: command line, ``ORTHOSIS_GATEWAY_*`` environment variables, a
``--settings-file`` (dotenv), then these defaults."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from orthosis_services.bus.device_settings import split_comma_list
from orthosis_services.bus.service_settings import DeviceServiceSettings, cli_flag

SourceKind = Literal["simulated", "csv", "serial", "myo"]
Pacing = Literal["realtime", "asap", "lockstep"]

_SIMULATED = cli_flag(group="simulated source")
_PACING = cli_flag(group="pacing")


class GatewaySettings(DeviceServiceSettings):
    model_config = SettingsConfigDict(env_prefix="ORTHOSIS_GATEWAY_")

    source: SourceKind = Field("simulated", description="where samples come from")
    seed: int = Field(
        0, ge=0, description="subject seed of the first device (device i: seed + i)",
        json_schema_extra=cli_flag(metavar="SEED", group="simulated source"),
    )  # fmt: skip
    script: Literal["free", "abbreviated"] = Field(
        "free", description="what the simulated subject does", json_schema_extra=_SIMULATED
    )
    follow_cues: bool = Field(
        False,
        description="free script: the subject follows the calibration cues published on the bus",
        json_schema_extra=_SIMULATED,
    )
    emg_kind: Literal["envelope", "raw"] = Field(
        "envelope", description="EMG the simulated armband sends", json_schema_extra=_SIMULATED
    )
    duration_s: float | None = Field(
        None, gt=0.0,
        description="sensor time to stream (without: the free script is endless, the "
        "abbreviated one the protocol's length)",
        json_schema_extra=_SIMULATED,
    )  # fmt: skip
    recordings: Annotated[list[Path], NoDecode] = Field(
        default_factory=list,
        description="lab CSV log, one per device or one for all",
        json_schema_extra=cli_flag("--recording", metavar="FILE", group="csv source"),
    )
    ports: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="serial device (or pty, or capture file), one per device",
        json_schema_extra=cli_flag("--port", metavar="PATH", group="serial source"),
    )
    baud: int = Field(
        115_200, gt=0, description="serial speed",
        json_schema_extra=cli_flag(metavar="BAUD", group="serial source"),
    )  # fmt: skip
    reconnect: bool = Field(
        True,
        description="serial: when a port disappears (unplugged), report it and reopen it "
        "when it returns, instead of ending the source",
        json_schema_extra=cli_flag(group="serial source"),
    )
    myo_addresses: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Bluetooth address of the Myo armband (macOS: its CoreBluetooth UUID), "
        "one per device",
        json_schema_extra=cli_flag("--myo-address", metavar="ADDR", group="myo source"),
    )
    pacing: Pacing = Field(
        "realtime", description="when samples are published", json_schema_extra=_PACING
    )
    speed: float = Field(
        1.0, gt=0.0, le=1_000.0, description="realtime pacing: replay speed factor",
        json_schema_extra=cli_flag(metavar="FACTOR", group="pacing"),
    )  # fmt: skip
    lockstep_timeout_s: float = Field(
        10.0, gt=0.0, description="lockstep: how long to wait for a tick's motor command",
        json_schema_extra=_PACING,
    )  # fmt: skip
    # Ticks in flight in lockstep (see pacing.py for why more than one is still exact); 1 is
    # the strict handshake, ~32 keeps every process busy without filling any queue.
    lockstep_window: int = Field(
        1, ge=1, le=1024,
        description="lockstep: ticks in flight without a motor command yet (more is still exact)",
        json_schema_extra=cli_flag(metavar="TICKS", group="pacing"),
    )  # fmt: skip
    linger: bool = Field(
        False,
        description="stay (and stay present) after a finite source ends, until SIGTERM, "
        "instead of exiting 0",
    )
    wait_for: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="await the liveliness token of SERVICE for every device before streaming",
        json_schema_extra=cli_flag(metavar="SERVICE"),
    )

    @field_validator("recordings", "ports", "myo_addresses", "wait_for", mode="before")
    @classmethod
    def _split_lists(cls, value: Any) -> Any:
        return split_comma_list(value)

    @model_validator(mode="after")
    def _source_inputs(self) -> GatewaySettings:
        n = len(self.devices)
        if self.source == "csv" and len(self.recordings) not in (1, n):
            raise ValueError(f"source csv needs one --recording, or one per device ({n})")
        if self.source == "serial" and len(self.ports) != n:
            raise ValueError(f"source serial needs one --port per device ({n})")
        if self.source == "serial" and self.pacing == "lockstep":
            raise ValueError("pacing lockstep cannot hold back a live serial device")
        if self.source == "myo" and len(self.myo_addresses) != n:
            raise ValueError(f"source myo needs one --myo-address per device ({n})")
        if self.source == "myo" and self.pacing == "lockstep":
            raise ValueError("pacing lockstep cannot hold back a live Myo armband")
        if self.follow_cues and (self.source != "simulated" or self.script != "free"):
            raise ValueError("--follow-cues is only for source simulated with script free")
        if self.source != "csv" and self.recordings:
            raise ValueError("--recording is only for source csv")
        if self.source != "serial" and self.ports:
            raise ValueError("--port is only for source serial")
        if self.source != "myo" and self.myo_addresses:
            raise ValueError("--myo-address is only for source myo")
        return self

    def recording_of(self, index: int) -> Path:
        return self.recordings[index if len(self.recordings) > 1 else 0]
