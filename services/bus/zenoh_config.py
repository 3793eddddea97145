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
from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from orthosis_services.bus.device_settings import split_comma_list
from orthosis_services.bus.service_settings import (
    add_settings_arguments,
    cli_flag,
    settings_from_args,
)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
BUS_ENV_PREFIX = "ORTHOSIS_ZENOH_"
ZenohMode = Literal["client", "peer", "router"]

_ENDPOINT = re.compile(r"^[a-z0-9]+/\S+$")
# Flag destinations are prefixed so that they never collide with a service's own settings.
_DEST_PREFIX = "zenoh_"


class BusSettings(BaseSettings):
    """How a service reaches the bus. Environment: ``ORTHOSIS_ZENOH_MODE``,
    ``ORTHOSIS_ZENOH_CONNECT`` / ``ORTHOSIS_ZENOH_LISTEN`` (comma-separated endpoints),
    ``ORTHOSIS_ZENOH_MULTICAST_SCOUTING``, ``ORTHOSIS_ZENOH_CONFIG_FILE``."""

    model_config = SettingsConfigDict(env_prefix=BUS_ENV_PREFIX, extra="ignore", frozen=True)

    mode: ZenohMode = Field("client", description="Zenoh session mode")
    # None means "the default for the mode": a client or peer joins the local router, a router
    # connects nowhere (it would otherwise dial its own default listening port).
    connect: Annotated[list[str] | None, NoDecode] = Field(
        None,
        description=f"endpoint to connect to; without one a client or peer connects to "
        f"{DEFAULT_ENDPOINT}, a router nowhere",
        json_schema_extra=cli_flag(metavar="ENDPOINT"),
    )
    listen: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="endpoint to listen on (peer or router mode)",
        json_schema_extra=cli_flag(metavar="ENDPOINT"),
    )
    multicast_scouting: bool = Field(False, description="enable multicast scouting")
    config_file: Path | None = Field(
        None,
        description="Zenoh JSON5 config file used as the base, e.g. for TLS or access control",
        json_schema_extra=cli_flag("--zenoh-config", metavar="FILE"),
    )

    @field_validator("connect", "listen", mode="before")
    @classmethod
    def _split_endpoints(cls, value: Any) -> Any:
        return split_comma_list(value)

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
    add_settings_arguments(parser, BusSettings, dest_prefix=_DEST_PREFIX, group="zenoh")


def bus_settings_from_args(args: argparse.Namespace) -> BusSettings:
    """Bus settings from parsed ``add_bus_arguments`` arguments, the environment and the
    ``--settings-file`` if given; raises ``ValueError`` (pydantic's ``ValidationError``, or
    ``UnknownSettingError`` for a misspelt ``ORTHOSIS_ZENOH_*`` name)."""
    return settings_from_args(BusSettings, args, dest_prefix=_DEST_PREFIX)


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
    if json.loads(config.get_json(_QUEUE_SIZES)) == _ZENOH_QUEUE_SIZES:  # a file's own win
        config.insert_json5(_QUEUE_SIZES, json.dumps(_QUEUE_SIZES_OF_OURS))
    if json.loads(config.get_json(_AUTOCONNECT_STRATEGY)) is None:  # a file's own wins
        config.insert_json5(_AUTOCONNECT_STRATEGY, json.dumps(_ONE_DIALS_EACH_PEER))
    return config


# Peers that learn of each other by gossip both dial by default ("always"). Two peers that
# start (or restart) together then dial each other at once; with user/password
# authentication each side can refuse the other's attempt as a duplicate (Close(INVALID),
# zenoh#2577), which leaves the pair with no link. Zenoh does not retry a scouted peer
# until the gossip changes again, and since 1.9 a router does not forward between two peers
# of its region, so a stage stopped receiving its input until some other service restarted
# (seen after start-up and after the gateway and standardiser were killed together). With
# "greater-zid" only one of the two dials.
_AUTOCONNECT_STRATEGY = "scouting/gossip/autoconnect_strategy"
_ONE_DIALS_EACH_PEER = {"peer": {"to_router": "always", "to_peer": "greater-zid"}}


# Zenoh queues two batches per priority and drops a DROP message that finds both full for
# 1 ms. An express message is a batch of its own, so three control messages put within a
# millisecond while the transmit task waits for a core (a 2-core host running six services)
# lost the third: an oracle status once, which stalls a lockstep replay. Deeper queues
# absorb such bursts; a subscriber that is really too slow still makes them overflow.
_QUEUE_SIZES = "transport/link/tx/queue/size"
_ZENOH_QUEUE_SIZES = {
    "control": 2, "real_time": 2, "interactive_high": 2, "interactive_low": 2,
    "data_high": 2, "data": 2, "data_low": 2, "background": 2,
}  # fmt: skip
_QUEUE_SIZES_OF_OURS = {
    "control": 2, "real_time": 16, "interactive_high": 8, "interactive_low": 4,
    "data_high": 16, "data": 16, "data_low": 4, "background": 2,
}  # fmt: skip
