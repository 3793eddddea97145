"""The Foxglove bridge: serve live orthosis topics to the Foxglove app (Open connection →
Foxglove WebSocket → ws://127.0.0.1:8765), read-only, until SIGTERM/SIGINT."""

from __future__ import annotations

import argparse

from orthosis_services.bus import run_settings_service, service_parser
from orthosis_services.foxglove_bridge.service import SERVICE, FoxgloveBridge
from orthosis_services.foxglove_bridge.settings import FoxgloveBridgeSettings


def build_parser() -> argparse.ArgumentParser:
    return service_parser(FoxgloveBridgeSettings, SERVICE, __doc__)


def main(argv: list[str] | None = None) -> int:
    return run_settings_service(
        build_parser(), argv, FoxgloveBridgeSettings, SERVICE, FoxgloveBridge
    )
