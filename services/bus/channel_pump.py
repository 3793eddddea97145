"""Moves samples from a Zenoh ``FifoChannel`` into the service's own world, in a thread of ours.

Zenoh's handler ``recv()`` has no timeout, so a service that must also wake up on time (a
watchdog) cannot block on it; and code must never run inside a Zenoh callback. A pump thread
blocks on the channel and hands each sample to a sink that only enqueues; the thread ends when
the subscriber is undeclared or the session closes.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import zenoh

from orthosis_services.bus.entities import undeclare_quietly

logger = logging.getLogger(__name__)


class ChannelPump:
    """Drains ``subscriber``'s channel into ``sink`` on a daemon thread until ``close()``."""

    def __init__(
        self,
        subscriber: zenoh.Subscriber[zenoh.Handler[zenoh.Sample]],
        sink: Callable[[zenoh.Sample], None],
        *,
        name: str,
    ) -> None:
        self._subscriber = subscriber
        self._sink = sink
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for sample in self._subscriber.handler:
                self._sink(sample)
        except zenoh.ZError:
            pass  # "channel is empty and closed": the subscriber was undeclared.

    def close(self, timeout_s: float = 5.0) -> None:
        """Undeclare the subscriber and wait for the pump thread to finish."""
        undeclare_quietly(self._subscriber)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            logger.warning("pump thread %s did not stop within %g s", self._thread.name, timeout_s)
