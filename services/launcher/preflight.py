"""What ``orthosis up`` checks before it starts anything: what an earlier run of its state
dir left (a launcher still running is refused, its orphaned services are stopped), and that
its ports are free (a busy one is named with the process holding it)."""

from __future__ import annotations

import logging
from pathlib import Path

from orthosis_services.bus import ServiceError
from orthosis_services.launcher.options import LaunchOptions
from orthosis_services.launcher.port_holder import port_holder, port_is_free
from orthosis_services.launcher.previous_instance import find_previous, stop_services

logger = logging.getLogger(__name__)


class PreflightError(ServiceError):
    """Starting now would fail or do harm; the message says why and what to do."""


def check_before_start(options: LaunchOptions) -> None:
    """Raises ``PreflightError``."""
    take_over(options.state_dir.expanduser().resolve())
    check_ports(options)


def take_over(state_root: Path) -> None:
    """Refuse to run beside a live launcher of the same state dir; stop what a dead one left
    running (its services, had they outlived it), before anything of ours starts."""
    previous = find_previous(state_root)
    if previous is None:
        return
    if previous.launcher_running:
        raise PreflightError(
            f"another `orthosis up` (pid {previous.launcher_pid}) is running with the state dir "
            f"{state_root} (its logs: {previous.run}); stop it first (kill "
            f"{previous.launcher_pid}), or give another --state-dir"
        )
    if previous.services_running:
        left = ", ".join(f"{name} (pid {pid})" for name, pid in previous.services_running.items())
        logger.warning(
            "the previous `orthosis up` (pid %d, logs %s) is gone but left running: %s; "
            "stopping them",
            previous.launcher_pid, previous.run, left,
        )  # fmt: skip
        killed = stop_services(previous.services_running)
        if killed:
            logger.warning("killed (they did not stop on SIGTERM): %s", ", ".join(killed))


def check_ports(options: LaunchOptions) -> None:
    """A busy port, named with the process holding it, before anything starts: otherwise a
    service would only time out on it."""
    wanted = [("the router's port", endpoint) for endpoint in options.listen]
    if "control_plane" in options.services:
        wanted.append(("the control plane's port", f"tcp/127.0.0.1:{options.control_plane_port}"))
    for what, endpoint in wanted:
        address = _tcp_address(endpoint)
        if address is None:
            continue  # not TCP (TLS, a Unix socket...): Zenoh says why if it cannot listen
        host, port = address
        try:
            free = port_is_free(host, port)
        except OSError as error:
            raise PreflightError(f"cannot listen on {endpoint} ({what}): {error}") from None
        if not free:
            holder = port_holder(port) or "a process this user cannot see"
            raise PreflightError(
                f"{what} {port} ({endpoint}) is in use by {holder}: stop it, or choose "
                f"another port (--listen, --control-plane-port)"
            )


def _tcp_address(endpoint: str) -> tuple[str, int] | None:
    protocol, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if protocol != "tcp" or not port.isdigit():
        return None
    return host.strip("[]"), int(port)
