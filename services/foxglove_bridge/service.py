"""The Foxglove bridge: the served key expressions off the bus and onto Foxglove WebSocket
channels, one per key, each with the JSON schema its recordings carry.

The bridge only reads: it declares Zenoh subscribers and its presence tokens, never a
publisher, and its WebSocket server offers clients nothing to publish with. Concrete keys (the
default: every known topic of each device) are advertised at start, so the app lists them
before their first message; a key a wildcard names is advertised when its first valid message
arrives. A bad message is rejected, counted, logged and shown in the app's problems panel;
it never stops the bridge.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import foxglove
import zenoh

from orthosis.wire.topic_schemas import schema_of_topic
from orthosis_services.bus import Presence, RejectionReporter, topic_of
from orthosis_services.foxglove_bridge.bus_reader import BusMessage, BusReader
from orthosis_services.foxglove_bridge.channels import ServedChannels
from orthosis_services.foxglove_bridge.settings import FoxgloveBridgeSettings
from orthosis_services.foxglove_bridge.websocket_server import (
    StatusNotices,
    start_read_only_server,
)

logger = logging.getLogger(__name__)

SERVICE = "foxglove_bridge"
SERVER_NAME = "orthosis"
# How long one wait for bus input lasts: the latency of a stop and of rejection reports.
_DISPATCH_TIMEOUT_S = 0.1


class FoxgloveBridge:
    """The service. Receives an open session; ``serve`` runs until ``stop`` is set."""

    def __init__(
        self,
        session: zenoh.Session,
        settings: FoxgloveBridgeSettings,
        *,
        wall_clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self._session = session
        self._settings = settings
        self._wall_clock_ns = wall_clock_ns
        self.messages_served = 0

    def serve(self, stop: threading.Event) -> None:
        settings = self._settings
        context = foxglove.Context()  # the bridge's own: only its channels reach its server
        server = start_read_only_server(
            context, name=SERVER_NAME, host=settings.host, port=settings.port
        )
        channels = ServedChannels(context)
        reporter = RejectionReporter(
            SERVICE, StatusNotices(server), min_interval_s=settings.event_interval_s
        )
        try:
            self._relay(server.port, channels, reporter, stop)
        finally:
            server.stop()
            served_channels = len(channels)
            channels.close()
        logger.info(
            "served %d messages on %d channels; %d rejected",
            self.messages_served, served_channels, reporter.counter.total(),
        )  # fmt: skip

    def _relay(
        self,
        port: int,
        channels: ServedChannels,
        reporter: RejectionReporter,
        stop: threading.Event,
    ) -> None:
        """Advertise the concrete keys, subscribe, be present, then relay until ``stop``."""
        settings = self._settings
        subscriptions = settings.subscriptions()
        for key in subscriptions:
            schema = schema_of_topic(topic_of(key))
            if schema is not None and not _is_wild(key):
                channels.channel(key, schema)

        def forward(message: BusMessage) -> None:
            channel = channels.channel(message.key, message.schema)
            channel.log(message.payload, log_time=message.received_wall_ns)
            self.messages_served += 1

        with BusReader(
            self._session,
            subscriptions,
            reporter,
            capacity=settings.queue_capacity,
            max_payload_bytes=settings.max_payload_bytes,
            wall_clock_ns=self._wall_clock_ns,
        ) as reader:
            # Logged before the presence tokens: whoever waits for them finds the port.
            logger.info(
                "serving %s on Foxglove WebSocket ws://%s:%d (read-only)",
                _described(settings), settings.host, port,
            )  # fmt: skip
            with Presence(self._session, SERVICE, settings.devices):
                while not stop.is_set():
                    reader.dispatch(_DISPATCH_TIMEOUT_S, forward)
                    reporter.flush()


def _described(settings: FoxgloveBridgeSettings) -> str:
    if settings.key_expressions or not settings.devices:
        return ", ".join(settings.subscriptions())
    return f"every topic of {', '.join(settings.devices)}"


def _is_wild(key_expression: str) -> bool:
    return any(chunk in ("*", "**") or "$*" in chunk for chunk in key_expression.split("/"))
