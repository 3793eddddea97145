"""The oracle (updater) service: run the disagreement oracle on each tick's learner outputs,
update the learners when the pool is full and announce each new model version."""

from __future__ import annotations

import argparse

from orthosis_services.bus.model_service_cli import run_model_service
from orthosis_services.bus.service_runtime import service_parser
from orthosis_services.oracle.device_oracle import SERVICE
from orthosis_services.oracle.service import OracleService
from orthosis_services.oracle.settings import OracleServiceSettings


def build_parser() -> argparse.ArgumentParser:
    return service_parser(OracleServiceSettings, SERVICE, __doc__)


def main(argv: list[str] | None = None) -> int:
    return run_model_service(build_parser(), argv, OracleServiceSettings, SERVICE, OracleService)
