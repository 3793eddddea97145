"""Command line of the standardiser:
``python -m orthosis_services.standardiser --device d1 --model model.json``."""

from __future__ import annotations

import argparse
import logging

from orthosis.errors import ModelFormatError
from orthosis.model.model_file import load_model
from orthosis_services.bus import (
    add_service_arguments,
    parse_service_settings,
    run_service,
)
from orthosis_services.standardiser.service import SERVICE, Standardiser
from orthosis_services.standardiser.settings import StandardiserSettings

logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    # SUPPRESS: only arguments actually given override the environment and the settings file.
    parser = argparse.ArgumentParser(
        prog="orthosis-standardiser",
        description="Align sensor topics onto 100 Hz ticks, standardise, publish features.",
        argument_default=argparse.SUPPRESS,
    )
    parser.add_argument(
        "--device", dest="devices", action="append", metavar="ID",
        help="device to serve, repeatable (env ORTHOSIS_STANDARDISER_DEVICES=d1,d2)",
    )  # fmt: skip
    parser.add_argument("--model", metavar="PATH", help="model file (orthosis train -o)")
    parser.add_argument(
        "--emg-kind", choices=["auto", "envelope", "raw"],
        help="EMG kind expected (auto: from the first EMG sample)",
    )  # fmt: skip
    parser.add_argument(
        "--envelope-window-samples", type=int, metavar="N",
        help="raw EMG: samples in the mean-absolute-value envelope (40 = 0.2 s at 200 Hz)",
    )  # fmt: skip
    parser.add_argument(
        "--max-time-jump-s", type=float, metavar="S",
        help="reject samples this far ahead of the device's newest (10)",
    )  # fmt: skip
    parser.add_argument(
        "--alignment-lateness-ms", type=float, metavar="MS",
        help="how much sensor time a silent modality may hold the others back (100)",
    )  # fmt: skip
    parser.add_argument(
        "--query-model", action=argparse.BooleanOptionalAction,
        help="query keys.model for the current model at start-up (on)",
    )  # fmt: skip
    parser.add_argument(
        "--event-interval-s", type=float, metavar="S",
        help="minimum interval between rejection events of one kind (1)",
    )  # fmt: skip
    parser.add_argument(
        "--resync-after-s", type=float, metavar="S",
        help="silence after which a stream may restart its sequence numbers (1)",
    )  # fmt: skip
    add_service_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    settings, bus = parse_service_settings(parser, argv, StandardiserSettings)
    try:
        model = load_model(settings.model)
    except ModelFormatError as error:
        logger.error("%s: %s", SERVICE, error)
        return 1
    return run_service(
        SERVICE, bus, lambda session, stop: Standardiser(session, settings, model).serve(stop)
    )
