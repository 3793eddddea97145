"""The Foxglove channel of each served key: its topic is the Zenoh key, its schema the one the
recorder writes into MCAP for that topic (``orthosis.wire.topic_schemas``: same name, same
``jsonschema`` document), its messages the wire JSON byte for byte."""

from __future__ import annotations

import foxglove
from mcap.well_known import MessageEncoding, SchemaEncoding

from orthosis.wire import keys
from orthosis.wire.messages import Message
from orthosis.wire.topic_schemas import json_schema_bytes, schema_name


def channel_schema(schema: type[Message]) -> foxglove.Schema:
    """The schema a recording's channel of ``schema`` messages carries, for Foxglove."""
    return foxglove.Schema(
        name=schema_name(schema),
        encoding=SchemaEncoding.JSONSchema,
        data=json_schema_bytes(schema),
    )


class ServedChannels:
    """One channel per concrete key, created (and so advertised to every client) on first
    use; all of them in ``context``, the bridge's own, so that nothing else logs to them."""

    def __init__(self, context: foxglove.Context) -> None:
        self._context = context
        self._channels: dict[str, foxglove.Channel] = {}
        self._schemas: dict[type[Message], foxglove.Schema] = {}

    def __len__(self) -> int:
        return len(self._channels)

    def channel(self, key: str, schema: type[Message]) -> foxglove.Channel:
        """The channel of ``key`` (e.g. ``orthosis/d1/intent``) carrying ``schema``."""
        channel = self._channels.get(key)
        if channel is None:
            described = self._schemas.get(schema)
            if described is None:
                described = self._schemas[schema] = channel_schema(schema)
            channel = foxglove.Channel(
                key,
                schema=described,
                message_encoding=MessageEncoding.JSON,
                context=self._context,
                metadata={"device": keys.device_of(key), "zenoh_key": key},
            )
            self._channels[key] = channel
        return channel

    def close(self) -> None:
        for channel in self._channels.values():
            channel.close()
        self._channels.clear()
