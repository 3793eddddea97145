"""When the gateway sends its batch of sensor messages: at each reading of a live source, at
the end of each tick of a recording paced otherwise, or — for devices streaming in step
(recordings, simulated subjects: one thread, one pacer) — once every
one of them has ended the tick, so a host's devices cost the services one sample per tick
instead of one per device.

A device is never held back by a slower peer for longer than one of its own ticks: a device
that ends a new tick before a peer ended the last sends what is waiting at once.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from typing import Protocol

from orthosis_services.bus.stream_publisher import BatchSink


class TickFlush(Protocol):
    def reading_done(self, device: str) -> None:
        """``device`` has published a reading."""

    def tick_done(self, device: str) -> None:
        """``device`` has published the reading that completes a tick."""

    def finished(self, device: str) -> None:
        """``device``'s source has ended: nobody waits for it any more."""


class EachDeviceFlush:
    """Each device sends its own, at the end of each tick; with ``every_reading``, each reading
    at once. A live source (a serial line, a Myo) needs that: it ticks in its own phase, and
    a frame's readings can follow the EMG frame that completes the tick (the encoder after
    the EMG on the serial line), which would otherwise wait a tick for the next batch."""

    def __init__(self, sink: BatchSink, *, every_reading: bool) -> None:
        self._sink = sink
        self._every_reading = every_reading

    def reading_done(self, device: str) -> None:
        if self._every_reading:
            self._sink.flush()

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

    def reading_done(self, device: str) -> None:
        pass  # in step, a tick's readings go together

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
