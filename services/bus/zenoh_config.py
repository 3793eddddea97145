"""One place that turns CLI arguments, ``ORTHOSIS_ZENOH_*`` environment variables and an
optional Zenoh config file into a ``zenoh.Config``.

Precedence, highest first: command line, environment, ``--settings-file`` (dotenv), defaults.
Multicast scouting is off unless asked for: endpoints are always explicit, so tests and
clinics never discover (or get discovered by) a stranger's router by accident.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Annotated, Any, Literal

import zenoh
from pydantic import field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from orthosis_services.bus.settings_loading import load_settings

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ZenohMode = Literal["client", "peer", "router"]

_ENDPOINT = re.compile(r"^[a-z0-9]+/\S+$")
# argparse destination -> BusSettings field; prefixed so they never collide with a service's own.
_ARGUMENT_FIELDS = {
    "zenoh_mode": "mode",
    "zenoh_connect": "connect",
    "zenoh_listen": "listen",
    "zenoh_multicast_scouting": "multicast_scouting",
    "zenoh_config_file": "config_file",
}


class BusSettings(BaseSettings):
    """How a service reaches the bus. Environment: ``ORTHOSIS_ZENOH_MODE``,
    ``ORTHOSIS_ZENOH_CONNECT`` / ``ORTHOSIS_ZENOH_LISTEN`` (comma-separated endpoints),
    ``ORTHOSIS_ZENOH_MULTICAST_SCOUTING``, ``ORTHOSIS_ZENOH_CONFIG_FILE``."""

    model_config = SettingsConfigDict(env_prefix="ORTHOSIS_ZENOH_", extra="ignore", frozen=True)

    mode: ZenohMode = "client"
    # None means "the default for the mode": a client or peer joins the local router, a router
    # connects nowhere (it would otherwise dial its own default listening port).
    connect: Annotated[list[str] | None, NoDecode] = None
    listen: Annotated[list[str], NoDecode] = []
    multicast_scouting: bool = False
    config_file: Path | None = None

    @field_validator("connect", "listen", mode="before")
    @classmethod
    def _split_endpoints(cls, value: Any) -> Any:
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @field_validator("connect", "listen")
    @classmethod
    def _check_endpoints(cls, value: list[str] | None) -> list[str] | None:
        for endpoint in value or []:
            if not _ENDPOINT.match(endpoint):
                raise ValueError(f"endpoint {endpoint!r} is not of the form proto/address")
        return value

    @model_validator(mode="after")
    def _client_needs_router(self) -> BusSettings:
        if self.mode == "client" and not self.connect_endpoints:
            raise ValueError("mode 'client' needs at least one connect endpoint")
        return self

    @property
    def connect_endpoints(self) -> list[str]:
        if self.connect is not None:
            return list(self.connect)
        return [] if self.mode == "router" else [DEFAULT_ENDPOINT]


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--connect``, ``--listen``, ``--mode``, ``--zenoh-config`` and
    ``--multicast-scouting``; absent arguments fall back to environment and defaults."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--connect",
        dest="zenoh_connect",
        action="append",
        metavar="ENDPOINT",
        default=argparse.SUPPRESS,
        help=f"endpoint to connect to, repeatable (default {DEFAULT_ENDPOINT}; none for a router)",
    )
    group.add_argument(
        "--listen",
        dest="zenoh_listen",
        action="append",
        metavar="ENDPOINT",
        default=argparse.SUPPRESS,
        help="endpoint to listen on, repeatable (peer or router mode)",
    )
    group.add_argument(
        "--mode",
        dest="zenoh_mode",
        choices=["client", "peer", "router"],
        default=argparse.SUPPRESS,
        help="Zenoh session mode (default client)",
    )
    group.add_argument(
        "--zenoh-config",
        dest="zenoh_config_file",
        type=Path,
        metavar="FILE",
        default=argparse.SUPPRESS,
        help="Zenoh JSON5 config file used as the base (TLS, ACL, ...)",
    )
    group.add_argument(
        "--multicast-scouting",
        dest="zenoh_multicast_scouting",
        action=argparse.BooleanOptionalAction,
        default=argparse.SUPPRESS,
        help="enable multicast scouting (off by default)",
    )


def bus_settings_from_args(args: argparse.Namespace) -> BusSettings:
    """Bus settings from parsed ``add_bus_arguments`` arguments, the environment and the
    ``--settings-file`` if given; raises ``ValueError`` (pydantic's ``ValidationError``, or
    ``UnknownSettingError`` for a misspelt ``ORTHOSIS_ZENOH_*`` name)."""
    given = {
        field: getattr(args, dest)
        for dest, field in _ARGUMENT_FIELDS.items()
        if hasattr(args, dest)
    }
    return load_settings(BusSettings, given, getattr(args, "settings_file", None))


def make_zenoh_config(settings: BusSettings) -> zenoh.Config:
    """A ``zenoh.Config``: the config file if any, overridden by the explicit settings."""
    config = (
        zenoh.Config.from_file(settings.config_file) if settings.config_file else zenoh.Config()
    )
    config.insert_json5("mode", json.dumps(settings.mode))
    config.insert_json5("connect/endpoints", json.dumps(settings.connect_endpoints))
    if settings.listen:
        config.insert_json5("listen/endpoints", json.dumps(settings.listen))
    config.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    return config
