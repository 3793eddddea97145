"""Command line of the oracle / updater service:
``python -m orthosis_services.oracle --device d1 --model model.json``."""

from __future__ import annotations

import argparse

from orthosis_services.bus.model_service_cli import model_service_parser, run_model_service
from orthosis_services.oracle.device_oracle import SERVICE
from orthosis_services.oracle.service import OracleService
from orthosis_services.oracle.settings import OracleServiceSettings


def build_parser() -> argparse.ArgumentParser:
    return model_service_parser(
        "orthosis-oracle",
        "Run the disagreement oracle on each tick's learner outputs, update the learners "
        "when the pool is full and announce each new model version.",
        "ORTHOSIS_ORACLE_",
    )


def main(argv: list[str] | None = None) -> int:
    return run_model_service(build_parser(), argv, OracleServiceSettings, SERVICE, OracleService)
