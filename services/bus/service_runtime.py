"""What every service's ``main()`` shares: settings from CLI/env/file, logging, one Zenoh
session opened (and always closed) by ``main()`` only, and a clean stop on SIGINT/SIGTERM.

A service itself is a ``serve(session, stop)`` callable: it receives an open session, runs in
the main thread until ``stop`` is set, and cleans up what it declared. Exit codes: 0 after a
clean stop, 1 when the session cannot be opened or the service fails.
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
from typing import Any, TypeVar

import zenoh
from pydantic_settings import BaseSettings

from orthosis_services.bus.errors import BusConnectionError
from orthosis_services.bus.settings_loading import load_settings
from orthosis_services.bus.zenoh_config import (
    BusSettings,
    add_bus_arguments,
    bus_settings_from_args,
    make_zenoh_config,
)

logger = logging.getLogger(__name__)

S = TypeVar("S", bound=BaseSettings)
Serve = Callable[[zenoh.Session, threading.Event], None]


def add_service_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments every service shares: the Zenoh group, ``--settings-file``, ``--log-level``.

    Build the parser with ``argument_default=argparse.SUPPRESS`` so that only the arguments
    actually given reach ``settings_from_args`` and the environment fills in the rest.
    """
    add_bus_arguments(parser)
    parser.add_argument(
        "--settings-file",
        type=Path,
        metavar="FILE",
        default=argparse.SUPPRESS,
        help="dotenv file of ORTHOSIS_* settings (below CLI and environment in precedence)",
    )
    parser.add_argument(
        "--log-level",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        default=argparse.SUPPRESS,
        help="log level (default INFO)",
    )


def settings_from_args(cls: type[S], args: argparse.Namespace) -> S:
    """``cls`` from the given CLI arguments whose names are fields of ``cls``, then the
    environment, then ``--settings-file``, then defaults. Raises ``ValueError`` (pydantic's
    ``ValidationError`` or ``UnknownSettingError``) naming what is wrong."""
    given: dict[str, Any] = {
        name: value for name, value in vars(args).items() if name in cls.model_fields
    }
    return load_settings(cls, given, getattr(args, "settings_file", None))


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
    configure_logging(getattr(settings, "log_level", "INFO"))
    return settings, bus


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
    with stop_on_signals(stop):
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
