"""Settings of the Foxglove bridge: command line, ``ORTHOSIS_FOXGLOVE_BRIDGE_*`` environment
variables, a ``--settings-file`` (dotenv), then these defaults."""

from __future__ import annotations

from typing import Annotated

from pydantic import AfterValidator, BeforeValidator, Field, field_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from orthosis.wire import keys
from orthosis.wire.topic_schemas import TOPIC_SCHEMAS
from orthosis_services.bus.device_settings import (
    KeyExpressions,
    check_devices,
    split_comma_list,
)
from orthosis_services.bus.service_settings import (
    DeviceServiceSettings,
    cli_flag,
    environment_only,
)
from orthosis_services.bus.typed_subscriber import DEFAULT_MAX_PAYLOAD_BYTES

# The port the Foxglove app proposes for a Foxglove WebSocket connection.
FOXGLOVE_PORT = 8765
EVERYTHING = f"{keys.ROOT}/**"

_WEBSOCKET = cli_flag(group="websocket")


class FoxgloveBridgeSettings(DeviceServiceSettings):
    model_config = SettingsConfigDict(env_prefix="ORTHOSIS_FOXGLOVE_BRIDGE_")

    # Unlike the pipeline's services, a monitor may watch every device: none given, it serves
    # orthosis/**. Given, they name the presence tokens and the default topics.
    devices: Annotated[
        list[str], NoDecode, BeforeValidator(split_comma_list), AfterValidator(check_devices)
    ] = Field(
        default_factory=list,
        description="serve every topic of this device; none: every device (orthosis/**)",
        json_schema_extra=cli_flag("--device", metavar="ID"),
    )
    key_expressions: KeyExpressions = Field(
        default_factory=list,
        description="serve only what this names (e.g. orthosis/d1/sensors/*); none: every "
        "topic of the devices",
        json_schema_extra=cli_flag("--key-expression", metavar="KEYEXPR"),
    )
    host: str = Field(
        "127.0.0.1",
        min_length=1,
        description="address the WebSocket server binds to: loopback unless you mean to "
        "serve the bus to the network (prefer an SSH tunnel, docs/foxglove.md)",
        json_schema_extra=_WEBSOCKET,
    )
    port: int = Field(
        FOXGLOVE_PORT,
        ge=0,
        le=65535,
        description="TCP port of the WebSocket server; 0: a free one (logged)",
        json_schema_extra=_WEBSOCKET,
    )
    queue_capacity: int = Field(
        16_384,
        ge=16,
        description="messages buffered between reception and the WebSocket; beyond, drops",
    )
    # A guard against a runaway publisher, as in every service that reads the bus.
    max_payload_bytes: int = Field(
        DEFAULT_MAX_PAYLOAD_BYTES,
        ge=1024,
        description="largest message payload served",
        json_schema_extra=environment_only(),
    )

    @field_validator("key_expressions")
    @classmethod
    def _per_device_keys(cls, value: list[str]) -> list[str]:
        for expression in value:  # under orthosis/ already (KeyExpressions)
            if expression.split("/")[1].startswith("@"):
                raise ValueError(
                    f"key expression {expression!r} names no device: the bridge serves the "
                    "per-device keys (orthosis/<device>/...), not the services' batches"
                )
        return value

    def subscriptions(self) -> list[str]:
        """What to serve: the filter; else every known topic of each device, each on its own
        concrete key (so that each channel is advertised before its first message); else
        everything under ``orthosis/``."""
        if self.key_expressions:
            return self.key_expressions
        if self.devices:
            return [
                f"{keys.device_root(device)}/{topic}"
                for device in self.devices
                for topic in TOPIC_SCHEMAS
            ]
        return [EVERYTHING]
