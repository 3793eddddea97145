"""Command line of the inference service:
``python -m orthosis_services.inference --device d1 --model model.json``."""

from __future__ import annotations

import argparse

from orthosis_services.bus.model_service_cli import model_service_parser, run_model_service
from orthosis_services.inference.device_inference import SERVICE
from orthosis_services.inference.service import InferenceService
from orthosis_services.inference.settings import InferenceSettings


def build_parser() -> argparse.ArgumentParser:
    parser = model_service_parser(
        "orthosis-inference",
        "Run the ensemble on each feature vector; publish learner outputs and intents; adopt "
        "oracle updates and config changes between ticks.",
        "ORTHOSIS_INFERENCE_",
    )
    parser.add_argument(
        "--oracle-wait-ms", type=float, metavar="MS",
        help="longest wait for the oracle's status of the previous tick (5)",
    )  # fmt: skip
    parser.add_argument(
        "--lockstep", action=argparse.BooleanOptionalAction,
        help="wait for the oracle without bound, for deterministic replay (off)",
    )  # fmt: skip
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_model_service(build_parser(), argv, InferenceSettings, SERVICE, InferenceService)
