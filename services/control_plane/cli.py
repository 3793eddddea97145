"""Command line of the control plane:
``python -m orthosis_services.control_plane --tokens-file tokens.txt --database cp.sqlite3``."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from orthosis_services.bus import add_service_arguments, parse_service_settings, run_service
from orthosis_services.control_plane.auth import Principal, Role, TokenRegistry, build_registry
from orthosis_services.control_plane.auth import generate_token as new_token
from orthosis_services.control_plane.errors import ControlPlaneError
from orthosis_services.control_plane.pipeline_link import SERVICE
from orthosis_services.control_plane.service import ControlPlane
from orthosis_services.control_plane.settings import ControlPlaneSettings

logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    # SUPPRESS: only arguments actually given override the environment and the settings file.
    parser = argparse.ArgumentParser(
        prog="orthosis-control-plane",
        description="HTTP API and web page for therapists: thresholds, snapshots, calibration.",
        argument_default=argparse.SUPPRESS,
    )
    parser.add_argument("--host", metavar="ADDRESS", help="address to bind (127.0.0.1)")
    parser.add_argument("--port", type=int, metavar="PORT", help="HTTP port (8000)")
    parser.add_argument(
        "--database", type=Path, metavar="FILE",
        help="SQLite file of config, snapshots and audit log (control-plane.sqlite3)",
    )  # fmt: skip
    parser.add_argument(
        "--tokens-file", type=Path, metavar="FILE",
        help="'role name token' per line (env ORTHOSIS_CONTROL_PLANE_TOKENS=role:name:token,...)",
    )  # fmt: skip
    parser.add_argument(
        "--development", action="store_true",
        help="accept weak or missing tokens (a therapist token is generated if none); "
        "never in a clinic",
    )  # fmt: skip
    parser.add_argument(
        "--device", dest="devices", action="append", metavar="ID",
        help="device known before it is seen on the bus, repeatable",
    )  # fmt: skip
    parser.add_argument(
        "--cors-origin", dest="cors_origins", action="append", metavar="ORIGIN",
        help="origin allowed by CORS, repeatable (none: CORS off)",
    )  # fmt: skip
    parser.add_argument(
        "--ack-timeout-s", type=float, metavar="S",
        help="longest wait for inference to confirm a change (5)",
    )  # fmt: skip
    parser.add_argument(
        "--snapshot-every-updates", type=int, metavar="N",
        help="automatic snapshot every N oracle updates of a device (0: off)",
    )  # fmt: skip
    add_service_arguments(parser)
    return parser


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
