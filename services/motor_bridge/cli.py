"""Command line of the motor bridge: ``python -m orthosis_services.motor_bridge --device d1``."""

from __future__ import annotations

import argparse

from orthosis_services.bus import (
    add_service_arguments,
    parse_service_settings,
    run_service,
)
from orthosis_services.motor_bridge.service import SERVICE, MotorBridge
from orthosis_services.motor_bridge.settings import MotorBridgeSettings


def build_parser() -> argparse.ArgumentParser:
    # SUPPRESS: only arguments actually given override the environment and the settings file.
    parser = argparse.ArgumentParser(
        prog="orthosis-motor-bridge",
        description="Turn intents into motor commands, with watchdog, override and limits.",
        argument_default=argparse.SUPPRESS,
    )
    parser.add_argument(
        "--device", dest="devices", action="append", metavar="ID",
        help="device to serve, repeatable (env ORTHOSIS_MOTOR_BRIDGE_DEVICES=d1,d2)",
    )  # fmt: skip
    parser.add_argument(
        "--model-version", type=int, metavar="N",
        help="model version accepted from start (later ones come from keys.model announcements)",
    )  # fmt: skip
    parser.add_argument(
        "--watchdog-timeout-ms", type=float, metavar="MS",
        help="hold the motor when no fresh intent for this long, wall or sensor time (100)",
    )  # fmt: skip
    parser.add_argument(
        "--calibration-lapse-s", type=float, metavar="S",
        help="end a calibration whose motor commands stopped for this long, holding (2)",
    )  # fmt: skip
    parser.add_argument("--state-rate-hz", type=float, metavar="HZ", help="motor state rate (100)")
    parser.add_argument(
        "--event-interval-s", type=float, metavar="S",
        help="minimum interval between rejection events of one kind (1)",
    )  # fmt: skip
    parser.add_argument(
        "--resync-after-s", type=float, metavar="S",
        help="silence after which a stream may restart its sequence numbers (1)",
    )  # fmt: skip
    parser.add_argument(
        "--query-model", action=argparse.BooleanOptionalAction,
        help="ask the keys.model queryables for their versions at start-up and when an intent "
        "of a not yet announced version arrives (on)",
    )  # fmt: skip
    add_service_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    settings, bus = parse_service_settings(parser, argv, MotorBridgeSettings)
    return run_service(
        SERVICE, bus, lambda session, stop: MotorBridge(session, settings).serve(stop)
    )
