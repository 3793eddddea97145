"""Command line of the gateway, e.g. ``orthosis-gateway --device d1 --source simulated``;
sources are opened (a CSV validated, a port configured) before the session is."""

from __future__ import annotations

import argparse
import logging
import signal
from pathlib import Path

from orthosis.errors import OrthosisError
from orthosis_services.bus import (
    add_service_arguments,
    parse_service_settings,
    run_service,
)
from orthosis_services.gateway.csv_source import CsvSource
from orthosis_services.gateway.serial_source import SerialLineSource, open_serial_port
from orthosis_services.gateway.service import SERVICE, Gateway
from orthosis_services.gateway.settings import GatewaySettings
from orthosis_services.gateway.simulated_source import CueFollowingSource, SimulatedSource
from orthosis_services.gateway.sources import SensorSource

logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    # SUPPRESS: only arguments actually given override the environment and the settings file.
    parser = argparse.ArgumentParser(
        prog="orthosis-gateway",
        description="Bring devices' sensors onto the bus: simulated, CSV replay or serial.",
        argument_default=argparse.SUPPRESS,
    )
    parser.add_argument(
        "--device", dest="devices", action="append", metavar="ID",
        help="device to serve, repeatable (env ORTHOSIS_GATEWAY_DEVICES=d1,d2)",
    )  # fmt: skip
    parser.add_argument(
        "--source", choices=["simulated", "csv", "serial"], help="where samples come from"
    )
    simulated = parser.add_argument_group("simulated source")
    simulated.add_argument("--seed", type=int, help="subject seed of the first device (0)")
    simulated.add_argument("--script", choices=["free", "abbreviated"], help="(free)")
    simulated.add_argument(
        "--follow-cues", action=argparse.BooleanOptionalAction,
        help="free script: the subject follows the calibration cues published on the bus",
    )  # fmt: skip
    simulated.add_argument("--emg-kind", choices=["envelope", "raw"], help="(envelope)")
    simulated.add_argument(
        "--duration-s", type=float, metavar="S",
        help="sensor time to stream (free: endless; abbreviated: the protocol's length)",
    )  # fmt: skip
    recorded = parser.add_argument_group("csv source")
    recorded.add_argument(
        "--recording", dest="recordings", action="append", type=Path, metavar="FILE",
        help="lab CSV log, one per device or one for all, repeatable",
    )  # fmt: skip
    serial = parser.add_argument_group("serial source")
    serial.add_argument(
        "--port", dest="ports", action="append", metavar="PATH",
        help="serial device (or pty, or capture file), one per device, repeatable",
    )  # fmt: skip
    serial.add_argument("--baud", type=int, help="serial speed (115200)")
    pacing = parser.add_argument_group("pacing")
    pacing.add_argument("--pacing", choices=["realtime", "asap", "lockstep"], help="(realtime)")
    pacing.add_argument("--speed", type=float, help="realtime pacing: replay speed factor (1)")
    pacing.add_argument(
        "--lockstep-timeout-s", type=float, metavar="S",
        help="lockstep: how long to wait for a tick's motor command (10)",
    )  # fmt: skip
    pacing.add_argument(
        "--lockstep-window", type=int, metavar="TICKS",
        help="lockstep: ticks in flight without a motor command yet (1; still exact above)",
    )  # fmt: skip
    parser.add_argument(
        "--linger", action=argparse.BooleanOptionalAction,
        help="stay (and stay present) after a finite source ends, until SIGTERM (off: exit 0)",
    )  # fmt: skip
    parser.add_argument(
        "--wait-for", dest="wait_for", action="append", metavar="SERVICE",
        help="await the liveliness token of SERVICE for every device before streaming",
    )  # fmt: skip
    parser.add_argument(
        "--event-interval-s", type=float, metavar="S",
        help="minimum interval between rejection events of one kind (1)",
    )  # fmt: skip
    add_service_arguments(parser)
    return parser


def open_sources(settings: GatewaySettings) -> dict[str, SensorSource]:
    """One source per device; raises ``OrthosisError`` (a bad CSV) or ``OSError`` (a port)."""
    sources: dict[str, SensorSource] = {}
    try:
        for index, device in enumerate(settings.devices):
            if settings.source == "simulated" and settings.follow_cues:
                sources[device] = CueFollowingSource(
                    settings.seed + index,
                    emg_kind=settings.emg_kind,
                    duration_s=settings.duration_s,
                )
            elif settings.source == "simulated":
                sources[device] = SimulatedSource(
                    settings.seed + index,
                    script=settings.script,
                    emg_kind=settings.emg_kind,
                    duration_s=settings.duration_s,
                )
            elif settings.source == "csv":
                sources[device] = CsvSource(settings.recording_of(index))
            else:
                port = settings.ports[index]
                sources[device] = SerialLineSource(
                    open_serial_port(port, settings.baud), description=f"serial port {port}"
                )
    except (OrthosisError, OSError):
        close_sources(sources)
        raise
    return sources


def close_sources(sources: dict[str, SensorSource]) -> None:
    for source in sources.values():
        source.close()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    settings, bus = parse_service_settings(parser, argv, GatewaySettings)
    try:
        sources = open_sources(settings)
    except (OrthosisError, OSError) as error:
        logger.error("%s: cannot open the source: %s", SERVICE, error)
        return 1
    try:
        return run_service(
            SERVICE, bus, lambda session, stop: Gateway(session, settings, sources).serve(stop)
        )
    finally:
        # The gateway also ends by itself (a finite source): a SIGTERM that arrives while
        # it is already on its way out must not turn its exit code into -15.
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, signal.SIG_IGN)
        close_sources(sources)
