"""The bridge from the link's threads to asyncio: each SSE client owns a bounded
``asyncio.Queue`` fed with ``loop.call_soon_threadsafe``; a slow client loses its oldest
items, never blocks the link or another client."""

from __future__ import annotations

import asyncio
import threading
from collections import defaultdict

from orthosis_services.control_plane.api_models import StreamItem

CLIENT_QUEUE_ITEMS = 256


class StreamClient:
    """One listener of one device's stream; read ``queue`` from its event loop."""

    def __init__(self, device: str, loop: asyncio.AbstractEventLoop) -> None:
        self.device = device
        self.loop = loop
        self.queue: asyncio.Queue[StreamItem] = asyncio.Queue(CLIENT_QUEUE_ITEMS)
        self.dropped = 0

    def _put(self, item: StreamItem) -> None:  # runs in the loop's thread
        if self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(item)


class StreamHub:
    """Thread-safe registry of stream clients per device."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._clients: dict[str, set[StreamClient]] = defaultdict(set)

    def join(self, device: str, loop: asyncio.AbstractEventLoop) -> StreamClient:
        client = StreamClient(device, loop)
        with self._lock:
            self._clients[device].add(client)
        return client

    def leave(self, client: StreamClient) -> None:
        with self._lock:
            self._clients[client.device].discard(client)

    def listened(self, device: str) -> bool:
        with self._lock:
            return bool(self._clients.get(device))

    def publish(self, device: str, item: StreamItem) -> None:
        """From any thread but the clients' loops."""
        with self._lock:
            clients = list(self._clients.get(device, ()))
        for client in clients:
            try:
                client.loop.call_soon_threadsafe(client._put, item)
            except RuntimeError:
                self.leave(client)  # its loop is closed: the server is shutting down
