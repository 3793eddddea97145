"""Start-up queries: fetch the current value of a key from its queryable into a subscription.

A ``get()`` right after start-up can return nothing (zenoh#2516), and the queryable's service
may start later than ours, so the query is retried a few times. Run it in a thread of yours.

``query_into`` makes a default ``get``: for a key that several services serve with possibly
different values (``keys.model``: inference and oracle) it returns one arbitrary reply; ask
every queryable there instead (``model_follower.fetch_announcements``).
"""

from __future__ import annotations

import logging
import threading
from typing import TypeVar

import zenoh

from orthosis.wire.messages import Message
from orthosis_services.bus.typed_subscriber import Subscription

logger = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)


def query_into(
    session: zenoh.Session,
    selector: str,
    subscription: Subscription[M],
    *,
    stop: threading.Event,
    attempts: int = 10,
    timeout_s: float = 1.0,
    retry_interval_s: float = 0.5,
) -> bool:
    """Query ``selector`` until a reply arrives (at most ``attempts`` times, stopping early when
    ``stop`` is set) and offer each reply to ``subscription`` as if it had been published, so it
    is validated and handled like any other sample. Return whether any reply arrived."""
    for attempt in range(1, attempts + 1):
        got_reply = False
        try:
            for reply in session.get(selector, timeout=timeout_s):
                if reply.ok is not None:
                    subscription.offer(str(reply.ok.key_expr), reply.ok.payload.to_bytes())
                    got_reply = True
                elif reply.err is not None:
                    logger.warning("query %s: error reply %s", selector, reply.err.payload)
        except zenoh.ZError as error:
            logger.info("query %s failed (attempt %d): %s", selector, attempt, error)
        if got_reply:
            return True
        if attempt < attempts and stop.wait(retry_interval_s):
            logger.info("query %s: stopped after %d attempt(s)", selector, attempt)
            return False
    logger.info("query %s: no reply after %d attempts", selector, attempts)
    return False
