"""Command line of the inference service:
``python -m orthosis_services.inference --device d1 --model model.json``."""

from __future__ import annotations

import argparse
import logging

from orthosis.errors import ModelFormatError
from orthosis_services.bus import (
    add_service_arguments,
    bus_settings_from_args,
    configure_logging,
    run_service,
    settings_from_args,
)
from orthosis_services.bus.model_source import load_device_models
from orthosis_services.inference.device_inference import SERVICE
from orthosis_services.inference.service import InferenceService
from orthosis_services.inference.settings import InferenceSettings

logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    # SUPPRESS: only arguments actually given override the environment and the settings file.
    parser = argparse.ArgumentParser(
        prog="orthosis-inference",
        description="Run the ensemble on each feature vector; publish learner outputs and "
        "intents; adopt oracle updates and config changes between ticks.",
        argument_default=argparse.SUPPRESS,
    )
    parser.add_argument(
        "--device", dest="devices", action="append", metavar="ID",
        help="device to serve, repeatable (env ORTHOSIS_INFERENCE_DEVICES=d1,d2)",
    )  # fmt: skip
    parser.add_argument(
        "--model", metavar="PATH", help="model file (orthosis train -o) of every device"
    )
    parser.add_argument(
        "--device-model", dest="device_models", action="append", metavar="ID=PATH",
        help="model file of one device, repeatable (overrides --model for that device)",
    )  # fmt: skip
    parser.add_argument(
        "--oracle-wait-ms", type=float, metavar="MS",
        help="longest wait for the oracle's status of the previous tick (5)",
    )  # fmt: skip
    parser.add_argument(
        "--lockstep", action=argparse.BooleanOptionalAction,
        help="wait for the oracle without bound, for deterministic replay (off)",
    )  # fmt: skip
    parser.add_argument(
        "--model-query-attempts", type=int, metavar="N",
        help="start-up queries of keys.model for a newer model than the file's (5; 0: none)",
    )  # fmt: skip
    parser.add_argument(
        "--query-config", action=argparse.BooleanOptionalAction,
        help="ask keys.config for the current config at start-up (on)",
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
    args = parser.parse_args(argv)
    try:
        settings = settings_from_args(InferenceSettings, args)
        bus = bus_settings_from_args(args)
    except ValueError as error:  # pydantic's ValidationError or an unknown setting name
        parser.error(str(error))
    configure_logging(settings.log_level)
    try:
        models = load_device_models(settings.devices, settings.model, settings.device_models)
    except ModelFormatError as error:
        logger.error("%s: %s", SERVICE, error)
        return 1
    return run_service(
        SERVICE, bus, lambda session, stop: InferenceService(session, settings, models).serve(stop)
    )
