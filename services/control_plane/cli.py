"""The control plane: HTTP API and web page for therapists (thresholds, snapshots,
calibration)."""

from __future__ import annotations

import argparse
import logging
import sys

from orthosis_services.bus import parse_service_settings, run_service, service_parser
from orthosis_services.control_plane.auth import Principal, Role, TokenRegistry, build_registry
from orthosis_services.control_plane.auth import generate_token as new_token
from orthosis_services.control_plane.errors import ControlPlaneError
from orthosis_services.control_plane.pipeline_link import SERVICE
from orthosis_services.control_plane.service import ControlPlane
from orthosis_services.control_plane.settings import ControlPlaneSettings

logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    return service_parser(ControlPlaneSettings, SERVICE, __doc__)


def registry_for(settings: ControlPlaneSettings) -> TokenRegistry:
    """The checked tokens; in development with none configured, one generated therapist
    token, logged so the developer can use it."""
    registry = build_registry(
        settings.tokens_file, settings.tokens, development=settings.development
    )
    if settings.development and len(registry) == 0:
        token = new_token()
        logger.warning("development mode, no tokens configured: therapist token %s", token)
        registry = TokenRegistry([(token, Principal("developer", Role.THERAPIST))])
    return registry


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    settings, bus = parse_service_settings(parser, argv, ControlPlaneSettings)
    try:
        registry = registry_for(settings)
    except ControlPlaneError as error:
        print(f"{parser.prog}: refusing to start: {error}", file=sys.stderr)
        return 2
    if settings.development:
        logger.warning("development mode: weak tokens are accepted; never use it in a clinic")
    return run_service(
        SERVICE, bus, lambda session, stop: ControlPlane(session, settings, registry).serve(stop)
    )
