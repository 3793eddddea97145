"""When the gateway sends its batch of sensor messages: at the end of each device's tick, or —
for devices streaming in step (recordings, simulated subjects: paced by sensor time from one
shared origin) — once every one of them has ended the tick, so a host's devices cost the
services one sample per tick instead of one per device.

A device is never held back by a slower peer for longer than one of its own ticks: a device
that ends a new tick before a peer ended the last sends what is waiting at once.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from typing import Protocol

from orthosis_services.bus.stream_publisher import BatchSink


class TickFlush(Protocol):
    def tick_done(self, device: str) -> None:
        """``device`` has published everything of its latest tick."""

    def finished(self, device: str) -> None:
        """``device``'s source has ended: nobody waits for it any more."""


class EachDeviceFlush:
    """Live sources (a serial line, a Myo) tick in their own phase: each sends its own."""

    def __init__(self, sink: BatchSink) -> None:
        self._sink = sink

    def tick_done(self, device: str) -> None:
        self._sink.flush()

    def finished(self, device: str) -> None:
        self._sink.flush()


class RoundFlush:
    """Devices in step: one batch per tick for all of them."""

    def __init__(self, sink: BatchSink, devices: Iterable[str]) -> None:
        self._sink = sink
        self._running = set(devices)
        self._done: set[str] = set()
        self._lock = threading.Lock()

    def tick_done(self, device: str) -> None:
        with self._lock:
            if device in self._done:  # a new tick before a peer ended the last: no waiting
                self._flush()
            self._done.add(device)
            if self._done >= self._running:
                self._flush()

    def finished(self, device: str) -> None:
        with self._lock:
            self._running.discard(device)
            self._flush()

    def _flush(self) -> None:
        self._sink.flush()
        self._done.clear()
