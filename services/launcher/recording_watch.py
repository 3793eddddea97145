"""Learns which file the recorder writes from its ``recording_started`` events, so the
launcher can print the exact path (the recorder names its files, one per start)."""

from __future__ import annotations

import queue

import zenoh

from orthosis.errors import InvalidInputError
from orthosis.wire import keys
from orthosis.wire.messages import Event, decode
from orthosis_services.bus.channel_pump import ChannelPump


class RecordingWatch:
    """Subscribes to ``device``'s events; declare it before the recorder starts."""

    def __init__(self, session: zenoh.Session, device: str) -> None:
        self._paths: queue.Queue[str] = queue.Queue()
        subscriber = session.declare_subscriber(
            keys.events(device), zenoh.handlers.FifoChannel(256)
        )
        self._pump = ChannelPump(subscriber, self._sink, name=f"recording watch {device}")

    def _sink(self, sample: zenoh.Sample) -> None:
        try:
            event = decode(Event, sample.payload.to_bytes())
        except InvalidInputError:
            return  # not ours to judge: the recorder and the services report bad events
        path = event.details.get("path")
        if event.service == "recorder" and event.kind == "recording_started" and path:
            self._paths.put(str(path))

    def next_path(self, timeout_s: float) -> str | None:
        """The next newly started recording's path, waiting at most ``timeout_s``."""
        try:
            return self._paths.get(timeout=timeout_s) if timeout_s > 0 else self._paths.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        self._pump.close()
