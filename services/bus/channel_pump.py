"""Moves what a Zenoh ``FifoChannel`` receives (samples, queries) into the service's own world,
in a thread of ours: the one way a service drains a Zenoh channel.

Zenoh's handler ``recv()`` has no timeout, so a service that must also wake up on time (a
watchdog) cannot block on it; and code must never run inside a Zenoh callback. A pump thread
blocks on the channel and hands each item to a sink (which enqueues, or answers a query); the
thread ends when the entity is undeclared or the session closes. (``Inbox`` alone takes samples
in a callback that only enqueues: on the 100 Hz path a pump's extra thread wake-up costs too
much latency.)
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator
from typing import Generic, Protocol, TypeVar

import zenoh

from orthosis_services.bus.entities import undeclare_quietly

logger = logging.getLogger(__name__)

T = TypeVar("T")
T_co = TypeVar("T_co", covariant=True)


class Channel(Protocol[T_co]):
    def __iter__(self) -> Iterator[T_co]: ...


class Drainable(Protocol[T_co]):
    """A declared subscriber or queryable with a channel handler."""

    @property
    def handler(self) -> Channel[T_co]: ...

    def undeclare(self) -> object: ...


class ChannelPump(Generic[T]):
    """Drains ``entity``'s channel into ``sink`` on a daemon thread until ``close()``."""

    def __init__(self, entity: Drainable[T], sink: Callable[[T], None], *, name: str) -> None:
        self._entity = entity
        self._sink = sink
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for item in self._entity.handler:
                self._sink(item)
        except zenoh.ZError:
            pass  # "channel is empty and closed": the entity was undeclared.

    def close(self, timeout_s: float = 5.0) -> None:
        """Undeclare the entity and wait for the pump thread to finish."""
        undeclare_quietly(self._entity)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            logger.warning("pump thread %s did not stop within %g s", self._thread.name, timeout_s)
