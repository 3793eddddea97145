"""The motor bridge: turn intents into motor commands, with watchdog, override and limits."""

from __future__ import annotations

import argparse

from orthosis_services.bus import run_settings_service, service_parser
from orthosis_services.motor_bridge.service import SERVICE, MotorBridge
from orthosis_services.motor_bridge.settings import MotorBridgeSettings


def build_parser() -> argparse.ArgumentParser:
    return service_parser(MotorBridgeSettings, SERVICE, __doc__)


def main(argv: list[str] | None = None) -> int:
    return run_settings_service(build_parser(), argv, MotorBridgeSettings, SERVICE, MotorBridge)
