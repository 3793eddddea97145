"""What ``orthosis up`` prints once everything is ready: the endpoint, the key expressions,
a one-line subscriber to copy, the model, the recordings and the logs."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

from orthosis.wire import keys
from orthosis.wire.topic_schemas import TOPIC_SCHEMAS
from orthosis_services.launcher.bus_access import BusAccess
from orthosis_services.launcher.control_plane_access import ControlPlaneAccess
from orthosis_services.launcher.default_model import ProvidedModel
from orthosis_services.launcher.options import LaunchOptions
from orthosis_services.launcher.service_plan import PlannedService, connect_endpoint
from orthosis_services.launcher.state_dir import StateLayout


def subscriber_snippet(monitor_config: Path, key_expr: str) -> str:
    """A shell command running a zenoh-python one-liner that prints every sample on
    ``key_expr``, connected with the monitor's config file (its read-only credentials)."""
    code = (
        f"import zenoh; s = zenoh.open(zenoh.Config.from_file({json.dumps(str(monitor_config))})); "
        # A named subscriber: a temporary one would be undeclared at once.
        f'sub = s.declare_subscriber("{key_expr}"); '
        "[print(x.key_expr, x.payload.to_string()) for x in sub]"
    )
    return f"python3 -u -c {shlex.quote(code)}"


def where_to_look(
    options: LaunchOptions,
    services: list[PlannedService],
    layout: StateLayout,
    model: ProvidedModel | None,
    recording: str | None,
    bus: BusAccess,
    access: ControlPlaneAccess | None = None,
) -> str:
    endpoint = connect_endpoint(options.listen[0])
    first = options.devices[0]
    lines = [
        f"orthosis is up: {', '.join(s.name for s in services)} "
        f"for device(s) {', '.join(options.devices)}",
        f"  router      {', '.join(options.listen)} (clients connect to {endpoint})",
    ]
    lines.append(f"  monitor     {bus.monitor_config} (read-only Zenoh client config)")
    for device in options.devices:
        lines.append(
            f"  keys        {keys.everything(device)}  (presence: {keys.alive(device, '*')})"
        )
    lines.append(f"  topics      {', '.join(TOPIC_SCHEMAS)}")  # every topic a device has
    if any(s.name == "device_emulator" for s in services):
        ports = ", ".join(str(layout.ports / f"{d}.tty") for d in options.devices)
        lines.append(f"  device      emulated orthosis on serial port(s) {ports}")
    if model is not None:
        lines.append(f"  model       {model.path} (version {model.version}, {model.origin})")
    if recording is not None:
        lines.append(f"  recording   {recording}")
    elif any(s.name == "recorder" for s in services):
        lines.append(f"  recordings  {layout.recordings}/")
    if access is not None:
        lines += [
            f"  control     {access.page_url}",
            f"              (therapist token {access.token}, development mode; "
            f"API {access.url}docs)",
        ]
    lines += [
        f"  logs        {layout.run_logs}/<service>.log",
        f"  watch       {subscriber_snippet(bus.monitor_config, keys.intent(first))}",
        "Ctrl-C (or SIGTERM) stops everything.",
    ]
    return "\n".join(lines)
