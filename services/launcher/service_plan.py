"""What ``orthosis up`` runs: each service's command line, the liveliness tokens that say it
is ready, when it starts and when it stops relative to the others."""

from __future__ import annotations

import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from orthosis.wire import keys
from orthosis_services.launcher.process_group import ChildSpec

# In pipeline order. The names are the packages (``orthosis_services.<name>``) and the
# services' liveliness names (``keys.alive(device, <name>)``), per docs/pipeline-contract.md.
SERVICES: tuple[str, ...] = (
    "device_emulator",
    "gateway",
    "standardiser",
    "inference",
    "oracle",
    "motor_bridge",
    "recorder",
    "control_plane",
)
MODEL_USERS = frozenset({"standardiser", "inference", "oracle"})

# The source starts last, once everything downstream listens, so the first tick is not lost
# (the recorder sees it too); it stops first, so the others drain in order. The motor bridge
# outlives the classifier (its watchdog holds the motor), the recorder outlives everyone. The
# emulated device is hardware: there from the first wave (its ports must exist before the
# gateway opens them) to the last (a real orthosis stays on when the software stops).
_START_WAVE = {"gateway": 1}
# The control plane stops with the source: no change reaches services that are stopping.
_STOP_PHASE = {
    "gateway": 0, "control_plane": 0, "standardiser": 1, "inference": 1, "oracle": 1,
    "motor_bridge": 2, "device_emulator": 4,
}  # fmt: skip
_LAST_STOP_PHASE = 3  # the recorder; then only the emulated hardware

_WILDCARD_HOST = re.compile(r"^(?P<proto>[a-z0-9]+)/(?P<host>0\.0\.0\.0|\[::\])(?P<rest>:.*)$")


DeviceSource = Literal["emulator", "simulated"]
"""``emulator``: the emulated orthosis on a serial line, closed loop (the default);
``simulated``: the gateway's scripted simulated subject, whose motor follows the script."""


@dataclass(frozen=True)
class PlanInputs:
    """Everything the services' command lines depend on."""

    devices: tuple[str, ...]
    seed: int
    connect: str
    model_path: Path | None
    model_version: int
    recordings_dir: Path
    log_dir: Path
    control_plane_port: int = 8000
    control_plane_database: Path | None = None
    control_plane_tokens: Path | None = None
    source: DeviceSource = "emulator"
    ports_dir: Path | None = None  # the emulator's serial ports
    # Each service's Zenoh config holding its own credentials (``bus_access``); a service
    # without one joins an open bus.
    zenoh_configs: Mapping[str, Path] = field(default_factory=dict)

    def ports(self) -> list[str]:
        """``--port PATH`` for every device, in device order."""
        if self.ports_dir is None:
            raise ValueError("the emulated devices need a ports directory")
        return [
            argument
            for device in self.devices
            for argument in ("--port", str(self.ports_dir / f"{device}.tty"))
        ]


@dataclass(frozen=True)
class PlannedService:
    name: str
    spec: ChildSpec
    start_wave: int
    ready_keys: tuple[str, ...]


def connect_endpoint(listen: str) -> str:
    """Where the children reach a router listening on ``listen``: a wildcard address
    (``0.0.0.0``, ``[::]``) accepts on every interface but cannot be dialled portably."""
    match = _WILDCARD_HOST.match(listen)
    if match is None:
        return listen
    loopback = "127.0.0.1" if match["host"] == "0.0.0.0" else "[::1]"
    return f"{match['proto']}/{loopback}{match['rest']}"


def parse_services(text: str) -> tuple[str, ...]:
    """``"motor_bridge,recorder"`` → the names in pipeline order; ``ValueError`` for unknown
    names (``-`` is accepted for ``_``: ``motor-bridge``)."""
    wanted = {part.strip().replace("-", "_") for part in text.split(",") if part.strip()}
    unknown = sorted(wanted - set(SERVICES))
    if unknown:
        raise ValueError(f"unknown service(s) {', '.join(unknown)}; known: {', '.join(SERVICES)}")
    if not wanted:
        raise ValueError("no service named")
    return tuple(name for name in SERVICES if name in wanted)


def service_arguments(name: str, inputs: PlanInputs) -> list[str]:
    """The service's own arguments (after the shared ``--mode/--connect/--device``)."""
    if name == "device_emulator":
        if inputs.ports_dir is None:
            raise ValueError("the device emulator needs a ports directory")
        return ["--port-dir", str(inputs.ports_dir), "--seed", str(inputs.seed)]
    if name == "gateway" and inputs.source == "emulator":
        return ["--source", "serial", *inputs.ports()]
    if name == "gateway":
        # The free-practising subject performs a cue as soon as one arrives, so a calibration
        # started from the control plane records what its labels say.
        return [
            "--source",
            "simulated",
            "--seed",
            str(inputs.seed),
            "--pacing",
            "realtime",
            "--follow-cues",
        ]
    if name in MODEL_USERS:
        if inputs.model_path is None:
            raise ValueError(f"{name} needs a model")
        return ["--model", str(inputs.model_path)]
    if name == "motor_bridge":
        motor = ["--motor", "serial", *inputs.ports()] if inputs.source == "emulator" else []
        return ["--model-version", str(inputs.model_version), *motor]
    if name == "recorder":
        return ["--directory", str(inputs.recordings_dir)]
    if name == "control_plane":
        if inputs.control_plane_database is None or inputs.control_plane_tokens is None:
            raise ValueError("the control plane needs a database and a tokens file")
        # Development mode: a local run, never a clinic (docs/control-plane.md).
        return [
            "--development", "--port", str(inputs.control_plane_port),
            "--database", str(inputs.control_plane_database),
            "--tokens-file", str(inputs.control_plane_tokens),
        ]  # fmt: skip
    raise ValueError(f"unknown service {name!r}")


def zenoh_config_arguments(name: str, inputs: PlanInputs) -> list[str]:
    """``--zenoh-config FILE`` when the service has credentials: in a file, never on the
    command line (which every user of the host can read in /proc)."""
    path = inputs.zenoh_configs.get(name)
    return [] if path is None else ["--zenoh-config", str(path)]


def plan(services: Sequence[str], inputs: PlanInputs) -> list[PlannedService]:
    planned = []
    for name in services:
        argv = (
            sys.executable, "-m", f"orthosis_services.{name}",
            # Peers of our router, whatever ORTHOSIS_ZENOH_* the shell exports: they find each
            # other through it (gossip) and link directly, on loopback only, so a sample
            # crosses one hop per stage instead of two (docs/performance.md: 3.4 → 3.1 ms
            # end to end idle, 4.8 → 3.3 ms under load); monitors connect to the router.
            "--mode", "peer", "--connect", inputs.connect, "--listen", "tcp/127.0.0.1:0",
            *[argument for device in inputs.devices for argument in ("--device", device)],
            *service_arguments(name, inputs),
            *zenoh_config_arguments(name, inputs),
        )  # fmt: skip
        planned.append(
            PlannedService(
                name=name,
                spec=ChildSpec(
                    name=name,
                    argv=argv,
                    log_path=inputs.log_dir / f"{name}.log",
                    stop_phase=_STOP_PHASE.get(name, _LAST_STOP_PHASE),
                ),
                start_wave=_START_WAVE.get(name, 0),
                ready_keys=tuple(keys.alive(device, name) for device in inputs.devices),
            )
        )
    return planned
