"""The Foxglove WebSocket server, read-only by construction: it advertises no capability (no
client publishing, services, parameters or playback control), so the app offers none and the
server refuses them; and its listener, should a client's message reach it anyway, drops it.
Nothing a client sends can reach the bus: the bridge holds no Zenoh publisher."""

from __future__ import annotations

import ipaddress
import logging

import foxglove
from foxglove.websocket import (
    ChannelView,
    Client,
    ClientChannel,
    ServerListener,
    WebSocketServer,
)

from orthosis.wire.messages import Event
from orthosis_services.bus import ServiceError

logger = logging.getLogger(__name__)


class FoxgloveBridgeError(ServiceError):
    """The bridge cannot serve (e.g. its port is taken)."""


class ReadOnlyListener(ServerListener):
    """Logs who watches what; refuses, with a log line, anything a client publishes (the
    protocol's other callbacks keep their defaults, which answer nothing)."""

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        logger.info("Foxglove client %d subscribed to %s", client.id, channel.topic)

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        logger.info("Foxglove client %d unsubscribed from %s", client.id, channel.topic)

    def on_client_advertise(self, client: Client, channel: ClientChannel) -> None:
        logger.warning(
            "Foxglove client %d advertised %s to publish on: refused, the bridge is read-only",
            client.id, channel.topic,
        )  # fmt: skip

    def on_message_data(self, client: Client, client_channel_id: int, data: bytes) -> None:
        logger.warning(
            "Foxglove client %d sent %d bytes on its channel %d: dropped, the bridge is read-only",
            client.id, len(data), client_channel_id,
        )  # fmt: skip


def start_read_only_server(
    context: foxglove.Context, *, name: str, host: str, port: int
) -> WebSocketServer:
    """Serve ``context``'s channels on ``host``:``port`` (0: a free port, see ``.port``)."""
    if not _is_loopback(host):
        logger.warning(
            "serving the bus on %s: anyone who reaches that address can watch it "
            "(an SSH tunnel to 127.0.0.1 is the safer way, docs/foxglove.md)",
            host,
        )
    try:
        return foxglove.start_server(
            name=name,
            host=host,
            port=port,
            capabilities=[],
            server_listener=ReadOnlyListener(),
            context=context,
        )
    except RuntimeError as error:
        raise FoxgloveBridgeError(
            f"cannot serve Foxglove WebSocket on {host}:{port}: {error}"
        ) from None


class StatusNotices:
    """A ``RejectionReporter`` sink: each (rate-limited) rejection event becomes a warning in
    the Foxglove app's problems panel, one per device, topic and reason."""

    def __init__(self, server: WebSocketServer) -> None:
        self._server = server

    def __call__(self, event: Event) -> None:
        details = event.details
        topic, reason = details.get("topic"), details.get("reason")
        self._server.publish_status(
            f"{event.device}: {event.text} [{reason}, {details.get('count')} so far]",
            foxglove.StatusLevel.Warning,
            id=f"{event.kind}/{event.device}/{topic}/{reason}",
        )


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False
