"""What every service's ``main()`` shares: settings from CLI/env/file, logging, one Zenoh
session opened (and always closed) by ``main()`` only, and a clean stop on SIGINT/SIGTERM.

A service itself is a ``serve(session, stop)`` callable: it receives an open session, runs in
the main thread until ``stop`` is set, and cleans up what it declared. Exit codes: 0 after a
clean stop, 1 when the session cannot be opened or the service fails. Under systemd its loop
tells when it serves and that it still turns (``systemd_notify.LIVENESS``).
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import Protocol, TypeVar

import zenoh

from orthosis_services.bus.errors import BusConnectionError
from orthosis_services.bus.lifeline import watch_lifeline
from orthosis_services.bus.service_settings import (
    ServiceSettings,
    add_settings_arguments,
    environment_epilog,
    settings_from_args,
)
from orthosis_services.bus.systemd_notify import systemd_notifications
from orthosis_services.bus.zenoh_config import (
    BUS_ENV_PREFIX,
    BusSettings,
    add_bus_arguments,
    bus_settings_from_args,
    make_zenoh_config,
)

logger = logging.getLogger(__name__)

S = TypeVar("S", bound=ServiceSettings)
Serve = Callable[[zenoh.Session, threading.Event], None]


class Serving(Protocol):
    def serve(self, stop: threading.Event) -> None: ...


def add_service_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments every service shares that are no service setting: the Zenoh group and
    ``--settings-file``. Absent, they fall back to the environment and the defaults."""
    add_bus_arguments(parser)
    parser.add_argument(
        "--settings-file",
        type=Path,
        metavar="FILE",
        default=argparse.SUPPRESS,
        help="dotenv file of ORTHOSIS_* settings (below CLI and environment in precedence)",
    )


def service_parser(
    settings_class: type[ServiceSettings], service: str, description: str | None
) -> argparse.ArgumentParser:
    """The whole command line of ``service`` (``orthosis-<service>``): a flag per setting of
    ``settings_class``, then the shared arguments; the help ends with where else the settings
    come from. ``description``, the help's first paragraph, is its cli module's docstring."""
    epilog = environment_epilog(settings_class, {"zenoh": BUS_ENV_PREFIX})
    parser = argparse.ArgumentParser(
        prog="orthosis-" + service.replace("_", "-"), description=description, epilog=epilog
    )
    add_settings_arguments(parser, settings_class)
    add_service_arguments(parser)
    return parser


def parse_service_settings(
    parser: argparse.ArgumentParser, argv: list[str] | None, settings_class: type[S]
) -> tuple[S, BusSettings]:
    """Parse a service's command line into its settings and its bus settings, exiting with
    code 2 and the reason on bad settings; then configure logging at the chosen level."""
    args = parser.parse_args(argv)
    try:
        settings = settings_from_args(settings_class, args)
        bus = bus_settings_from_args(args)
    except ValueError as error:  # pydantic's ValidationError or an unknown setting name
        parser.error(str(error))
    configure_logging(settings.log_level)
    return settings, bus


def run_settings_service(
    parser: argparse.ArgumentParser,
    argv: list[str] | None,
    settings_class: type[S],
    service: str,
    make: Callable[[zenoh.Session, S], Serving],
) -> int:
    """``main()`` of a service built from its session and settings alone: parse (exit 2 on
    bad settings), then run it until SIGINT/SIGTERM."""
    settings, bus = parse_service_settings(parser, argv, settings_class)
    return run_service(service, bus, lambda session, stop: make(session, settings).serve(stop))


def configure_logging(level: str) -> None:
    logging.basicConfig(
        level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", force=True
    )


@contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[threading.Event]:
    """Set ``stop`` on SIGINT or SIGTERM while the block runs (main thread only)."""

    def handle(signum: int, _frame: FrameType | None) -> None:
        logger.info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, handle) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def open_session(settings: BusSettings) -> zenoh.Session:
    """Open a session or raise ``BusConnectionError`` saying where it tried to connect."""
    # Zenoh's own warnings (a refused link, a dropped route) go to the service's log;
    # RUST_LOG, when set, chooses more (e.g. RUST_LOG=zenoh=debug).
    zenoh.init_log_from_env_or("warn")
    try:
        return zenoh.open(make_zenoh_config(settings))
    except zenoh.ZError as error:
        raise BusConnectionError(
            f"cannot open a Zenoh {settings.mode} session "
            f"(connect {settings.connect_endpoints}, listen {settings.listen}): {error}"
        ) from error


def run_service(name: str, bus: BusSettings, serve: Serve) -> int:
    """Open the session, run ``serve`` until SIGINT/SIGTERM, close everything; the exit code."""
    stop = threading.Event()
    with stop_on_signals(stop), systemd_notifications(stop):  # a unit's READY=1, WATCHDOG=1
        watch_lifeline(stop)  # started by ``orthosis up``: stop when it is gone
        try:
            session = open_session(bus)
        except BusConnectionError as error:
            logger.error("%s: %s", name, error)
            return 1
        with session:
            try:
                serve(session, stop)
            except Exception:
                # The one place a service's unexpected failure becomes an exit code.
                logger.exception("%s failed", name)
                return 1
    logger.info("%s stopped", name)
    return 0
