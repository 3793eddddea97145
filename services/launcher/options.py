"""The validated options of one ``orthosis up``: from the command line, checked before anything
is created, opened or started."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from orthosis.wire.keys import check_device_id
from orthosis_services.bus import DEFAULT_ENDPOINT, BusSettings
from orthosis_services.launcher.service_plan import SERVICES, DeviceSource, parse_services
from orthosis_services.launcher.state_dir import default_state_dir


class LaunchOptions(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    devices: tuple[str, ...] = Field(("sim1",), min_length=1)
    seed: int = Field(0, ge=0)
    source: DeviceSource = "emulator"
    model: Path | None = None
    listen: tuple[str, ...] = Field((DEFAULT_ENDPOINT,), min_length=1)
    state_dir: Path = Field(default_factory=default_state_dir)
    services: tuple[str, ...] = SERVICES
    multicast_scouting: bool = False
    zenoh_config: Path | None = None
    ready_timeout_s: float = Field(60.0, gt=0.0)
    stop_timeout_s: float = Field(10.0, gt=0.0)
    restart: bool = True
    control_plane_port: int = Field(8000, ge=1, le=65535)
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"

    @field_validator("devices")
    @classmethod
    def _check_devices(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for device in value:
            check_device_id(device)
        if len(set(value)) != len(value):
            raise ValueError(f"devices given more than once: {list(value)}")
        return value

    @field_validator("listen")
    @classmethod
    def _check_listen(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        try:
            BusSettings(mode="router", listen=list(value), connect=[])
        except ValidationError as error:
            raise ValueError(error.errors()[0]["msg"].removeprefix("Value error, ")) from None
        return value

    @field_validator("services")
    @classmethod
    def _check_services(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        return parse_services(",".join(value))

    @model_validator(mode="after")
    def _emulator_only_for_its_source(self) -> LaunchOptions:
        # Without emulated devices there is no emulator to run (a real device or the scripted
        # simulated subject takes its place).
        if self.source != "emulator" and "device_emulator" in self.services:
            services = tuple(name for name in self.services if name != "device_emulator")
            object.__setattr__(self, "services", services)  # frozen: set once, validating
        return self

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> LaunchOptions:
        """Raises ``ValueError`` naming the bad option and what is wrong with it."""
        services = parse_services(args.services) if args.services else SERVICES
        if args.no_recorder:
            services = tuple(name for name in services if name != "recorder")
        given = {
            "devices": tuple(args.devices) if args.devices else None,
            "seed": args.seed,
            "source": args.source,
            "model": args.model,
            "listen": tuple(args.listen) if args.listen else None,
            "state_dir": args.state_dir,
            "services": services,
            "multicast_scouting": args.multicast_scouting,
            "zenoh_config": args.zenoh_config,
            "ready_timeout_s": args.ready_timeout_s,
            "stop_timeout_s": args.stop_timeout_s,
            "restart": args.restart,
            "control_plane_port": args.control_plane_port,
            "log_level": args.log_level,
        }
        try:
            return cls.model_validate({k: v for k, v in given.items() if v is not None})
        except ValidationError as error:
            first = error.errors()[0]
            option = "--" + str(first["loc"][0]).replace("_", "-") if first["loc"] else "options"
            option = {"--devices": "--device"}.get(option, option)
            raise ValueError(f"{option}: {first['msg'].removeprefix('Value error, ')}") from None
