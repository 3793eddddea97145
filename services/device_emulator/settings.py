"""Settings of the device emulator: command line, ``ORTHOSIS_DEVICE_EMULATOR_*`` environment
variables, a ``--settings-file`` (dotenv), then these defaults."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from orthosis_services.bus.service_settings import DeviceServiceSettings, cli_flag
from orthosis_services.device_emulator.firmware import HEARTBEAT_TIMEOUT_US


class EmulatorSettings(DeviceServiceSettings):
    model_config = SettingsConfigDict(env_prefix="ORTHOSIS_DEVICE_EMULATOR_")

    port_dir: Path = Field(
        description="where each device's serial port appears, as the link <device>.tty",
        json_schema_extra=cli_flag(metavar="DIR"),
    )
    seed: int = Field(
        0, ge=0, description="subject seed of the first device (device i: seed + i)",
        json_schema_extra=cli_flag(metavar="SEED"),
    )  # fmt: skip
    emg_kind: Literal["envelope", "raw"] = Field(
        "envelope", description="EMG the emulated armband sends"
    )
    heartbeat_timeout_ms: float = Field(
        HEARTBEAT_TIMEOUT_US / 1e3, gt=0.0, le=10_000.0,
        description="the firmware holds the motor when no host command came for this long",
    )  # fmt: skip

    def port_of(self, device: str) -> Path:
        return self.port_dir / f"{device}.tty"
