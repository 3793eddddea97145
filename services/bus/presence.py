"""Service presence as Zenoh liveliness tokens ``keys.alive(device, service)``, and a
queryable on the same key that answers over the data path.

A service declares its tokens once it is ready (subscriptions declared), so "token present"
means "ready". A killed process's tokens vanish at once, a frozen one's after the lease (10 s).

A token says a service is up, not that a sample of ours would reach it: the router holds the
tokens, but it does not forward data between two peers of its region (Zenoh ≥ 1.9), so until
the two peers have linked and exchanged their declarations, a put reaches nobody. A lockstep
replay whose first ticks were lost that way waited for them forever. ``wait_until_reachable``
asks each service's queryable: its reply travelled the data path, after the declarations of
both sides (they come first on a new link).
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

_REACH_ATTEMPT_S = 0.25


class Presence:
    """Liveliness tokens of one service for its devices, and the queryables that answer on
    their keys (an empty reply), undeclared on ``close()``/exit."""

    def __init__(self, session: zenoh.Session, service: str, devices: Iterable[str]) -> None:
        self.keys = [keys.alive(device, service) for device in devices]
        self._queryables = [session.declare_queryable(key, _answer) for key in self.keys]
        liveliness = session.liveliness()
        self._tokens = [liveliness.declare_token(key) for key in self.keys]

    def close(self) -> None:
        for token in self._tokens:
            undeclare_quietly(token)
        for queryable in self._queryables:
            undeclare_quietly(queryable)
        self._tokens.clear()
        self._queryables.clear()

    def __enter__(self) -> Presence:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()


def _answer(query: zenoh.Query) -> None:
    # On a Zenoh thread: reply at once (an empty payload: that it arrived is the answer).
    query.reply(query.key_expr, b"")


def wait_until_reachable(
    session: zenoh.Session, token_keys: Iterable[str], timeout_s: float
) -> None:
    """Block until the service of every key in ``token_keys`` (``keys.alive``) has answered
    a query on it, or raise ``PresenceTimeoutError`` naming the others after ``timeout_s``."""
    pending = set(token_keys)
    deadline = time.monotonic() + timeout_s
    while pending:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise PresenceTimeoutError(sorted(pending), timeout_s, unreachable=True)
        # All at once; a query sent before the route existed gets no reply (zenoh#2516).
        attempt_s = min(_REACH_ATTEMPT_S, remaining)
        asked = [(key, session.get(key, timeout=attempt_s)) for key in sorted(pending)]
        for key, replies in asked:
            if any(reply.ok is not None for reply in replies):
                pending.discard(key)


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
