"""The gateway: bring devices' sensors onto the bus, simulated, replayed from a lab CSV log,
read from a serial port or from a Myo armband over Bluetooth LE."""

from __future__ import annotations

import argparse
import logging
import signal

from orthosis.errors import OrthosisError
from orthosis_services.bus import parse_service_settings, run_service, service_parser
from orthosis_services.gateway.csv_source import CsvSource
from orthosis_services.gateway.myo_source import MyoSource, bleak_connector
from orthosis_services.gateway.serial_source import SerialLineSource
from orthosis_services.gateway.service import SERVICE, Gateway
from orthosis_services.gateway.settings import GatewaySettings
from orthosis_services.gateway.simulated_source import CueFollowingSource, SimulatedSource
from orthosis_services.gateway.sources import SensorSource
from orthosis_services.serial_link.serial_port import SerialPort, is_capture_file, open_stream

logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    return service_parser(GatewaySettings, SERVICE, __doc__)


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
            elif settings.source == "myo":
                address = settings.myo_addresses[index]
                sources[device] = MyoSource(bleak_connector(address), description=f"Myo {address}")
            else:
                sources[device] = _serial_source(settings.ports[index], settings)
    except (OrthosisError, OSError):
        close_sources(sources)
        raise
    return sources


def _serial_source(port: str, settings: GatewaySettings) -> SerialLineSource:
    reopen = None
    if settings.reconnect and not is_capture_file(port):
        baud = settings.baud

        def reopen() -> SerialPort:
            return SerialPort(port, baud, discard_pending_input=True)

    return SerialLineSource(
        open_stream(port, settings.baud), description=f"serial port {port}", reopen=reopen
    )


def close_sources(sources: dict[str, SensorSource]) -> None:
    for source in sources.values():
        source.close()


def main(argv: list[str] | None = None) -> int:
    settings, bus = parse_service_settings(build_parser(), argv, GatewaySettings)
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
