"""The device emulator: emulated orthoses worn by simulated subjects, each on the serial
line of a pseudo-terminal (<port-dir>/<device>.tty) that the gateway reads and the motor
bridge writes to, exactly as with the hardware (docs/serial-protocol.md)."""

from __future__ import annotations

import argparse

from orthosis_services.bus import run_settings_service, service_parser
from orthosis_services.device_emulator.service import SERVICE, DeviceEmulator
from orthosis_services.device_emulator.settings import EmulatorSettings


def build_parser() -> argparse.ArgumentParser:
    return service_parser(EmulatorSettings, SERVICE, __doc__)


def main(argv: list[str] | None = None) -> int:
    return run_settings_service(build_parser(), argv, EmulatorSettings, SERVICE, DeviceEmulator)
