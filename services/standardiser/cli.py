"""The standardiser: align sensor topics onto 100 Hz ticks, standardise them and publish
features."""

from __future__ import annotations

import argparse
import logging

from orthosis.errors import ModelFormatError
from orthosis.model.model_file import load_model
from orthosis_services.bus import parse_service_settings, run_service, service_parser
from orthosis_services.standardiser.service import SERVICE, Standardiser
from orthosis_services.standardiser.settings import StandardiserSettings

logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    return service_parser(StandardiserSettings, SERVICE, __doc__)


def main(argv: list[str] | None = None) -> int:
    settings, bus = parse_service_settings(build_parser(), argv, StandardiserSettings)
    try:
        model = load_model(settings.model)
    except ModelFormatError as error:
        logger.error("%s: %s", SERVICE, error)
        return 1
    return run_service(
        SERVICE, bus, lambda session, stop: Standardiser(session, settings, model).serve(stop)
    )
