"""The inference service: run the ensemble on each feature vector, publish learner outputs and
intents, and adopt oracle updates and config changes between ticks."""

from __future__ import annotations

import argparse

from orthosis_services.bus.model_service_cli import run_model_service
from orthosis_services.bus.service_runtime import service_parser
from orthosis_services.inference.device_inference import SERVICE
from orthosis_services.inference.service import InferenceService
from orthosis_services.inference.settings import InferenceSettings


def build_parser() -> argparse.ArgumentParser:
    return service_parser(InferenceSettings, SERVICE, __doc__)


def main(argv: list[str] | None = None) -> int:
    return run_model_service(build_parser(), argv, InferenceSettings, SERVICE, InferenceService)
