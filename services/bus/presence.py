"""Service presence as Zenoh liveliness tokens ``keys.alive(device, service)``.

A service declares its tokens once it is ready (subscriptions declared), so "token present"
means "ready". A killed process's tokens vanish at once, a frozen one's after the lease (10 s).
"""

from __future__ import annotations

import queue
import time
from collections.abc import Iterable
from types import TracebackType

import zenoh

from orthosis.wire import keys
from orthosis_services.bus.channel_pump import ChannelPump
from orthosis_services.bus.entities import undeclare_quietly
from orthosis_services.bus.errors import PresenceTimeoutError


class Presence:
    """Liveliness tokens of one service for its devices, undeclared on ``close()``/exit."""

    def __init__(self, session: zenoh.Session, service: str, devices: Iterable[str]) -> None:
        self.keys = [keys.alive(device, service) for device in devices]
        liveliness = session.liveliness()
        self._tokens = [liveliness.declare_token(key) for key in self.keys]

    def close(self) -> None:
        for token in self._tokens:
            undeclare_quietly(token)
        self._tokens.clear()

    def __enter__(self) -> Presence:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()


def wait_for_presence(session: zenoh.Session, token_keys: Iterable[str], timeout_s: float) -> None:
    """Block until every key in ``token_keys`` has a liveliness token, or raise
    ``PresenceTimeoutError`` naming the missing ones after ``timeout_s``."""
    wanted = set(token_keys)
    present: set[str] = set()
    changes: queue.Queue[zenoh.Sample] = queue.Queue()
    liveliness = session.liveliness()
    pumps = [
        ChannelPump(
            liveliness.declare_subscriber(key, zenoh.handlers.FifoChannel(64), history=True),
            changes.put,
            name=f"presence {key}",
        )
        for key in wanted
    ]
    deadline = time.monotonic() + timeout_s
    try:
        while not wanted <= present:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise PresenceTimeoutError(sorted(wanted - present), timeout_s)
            try:
                sample = changes.get(timeout=remaining)
            except queue.Empty:
                continue
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                present.add(key)
            else:
                present.discard(key)
    finally:
        for pump in pumps:
            pump.close()
