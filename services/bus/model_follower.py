"""Follows the model of one device on ``keys.model(device)``: live announcements, the query of
every queryable (inference and oracle both serve the key) at start-up or when a version is
missing, each handed to the worker thread — validated by the inbox — with where it came from.
What an announcement means is decided by ``orthosis.model.model_lineage``.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator
from enum import Enum

import zenoh

from orthosis.errors import InvalidInputError
from orthosis.model.model_file import Model
from orthosis.model.model_lineage import (
    ModelDecision,
    ModelSwitch,
    Rejected,
    decide,
    newest_versions,
)
from orthosis.wire import keys
from orthosis.wire.messages import ModelAnnouncement, decode, encode
from orthosis_services.bus.errors import InputRejectedError
from orthosis_services.bus.typed_subscriber import Inbox, Precedence, Received

logger = logging.getLogger(__name__)


class Origin(Enum):
    ANNOUNCED = "announced"  # published on keys.model: taken in the order it arrives
    REPORTED = "reported"  # a queryable's reply: what it runs, possibly older than news since


ModelHandler = Callable[[Received[ModelAnnouncement], Origin], None]


class ModelFollower:
    """The model announcements of ``device`` into ``handler`` (worker thread), with at most one
    background query at a time whose replies reach ``handler`` as ``Origin.REPORTED``."""

    def __init__(
        self,
        session: zenoh.Session,
        inbox: Inbox,
        device: str,
        handler: ModelHandler,
        *,
        stop: threading.Event,
    ) -> None:
        self.device = device
        self._session = session
        self._stop = stop
        self._thread: threading.Thread | None = None
        key, urgent = keys.model(device), Precedence.URGENT
        # Urgent: a model applies from the next tick on, so it goes before queued input.
        inbox.subscribe(
            key, ModelAnnouncement, lambda r: handler(r, Origin.ANNOUNCED), precedence=urgent
        )
        self._replies = inbox.mailbox(
            key, ModelAnnouncement, lambda r: handler(r, Origin.REPORTED), precedence=urgent
        )

    def fetch(self, *, attempts: int, retry_interval_s: float = 0.2) -> list[ModelAnnouncement]:
        """Ask every queryable now, in this thread (see ``fetch_announcements``)."""
        return fetch_announcements(
            self._session,
            self.device,
            stop=self._stop,
            attempts=attempts,
            retry_interval_s=retry_interval_s,
        )

    def resume(
        self, running: Model, *, attempts: int
    ) -> tuple[ModelSwitch, ModelAnnouncement] | None:
        """The newest announced model that ``running`` may switch to (a restarted service
        resumes from it), or None; replies that are invalid or of another lineage are logged
        and passed over. Call after subscribing: news meanwhile is queued, not lost."""
        best: tuple[ModelSwitch, ModelAnnouncement] | None = None
        for announcement in self.fetch(attempts=attempts):
            if best is not None and announcement.model_version <= best[0].model.version:
                continue
            decision = decide(running, announcement)
            if isinstance(decision, Rejected):
                logger.warning("%s: ignoring an announced model: %s", self.device, decision.text)
            elif isinstance(decision, ModelSwitch):
                best = (decision, announcement)
        return best

    def query(
        self, *, attempts: int, retry_interval_s: float = 0.2, newest: int | None = None
    ) -> bool:
        """Start a background query unless one runs (call from one thread); whether one
        started. Its replies — only the ``newest`` versions, oldest first, if given — are
        handled in the worker thread like announcements, as ``Origin.REPORTED``."""
        if self._thread is not None and self._thread.is_alive():
            return False

        def run() -> None:
            replies = self.fetch(attempts=attempts, retry_interval_s=retry_interval_s)
            if newest is not None:
                replies = newest_versions(replies, newest)
            for announcement in replies:
                self._replies.offer(keys.model(self.device), encode(announcement))

        self._thread = threading.Thread(target=run, name=f"model query {self.device}", daemon=True)
        self._thread.start()
        return True

    def join(self, timeout_s: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)


def switch_of(decision: ModelDecision) -> ModelSwitch | None:
    """The switch a decision asks for, None if it changes nothing; ``InputRejectedError``
    (``invalid_model``, ``incompatible_model``) for a model that must not be taken up."""
    if isinstance(decision, Rejected):
        raise InputRejectedError(decision.reason.value, decision.text)
    return decision if isinstance(decision, ModelSwitch) else None


def fetch_announcements(
    session: zenoh.Session,
    device: str,
    *,
    stop: threading.Event,
    attempts: int,
    timeout_s: float = 1.0,
    retry_interval_s: float = 0.2,
) -> list[ModelAnnouncement]:
    """Ask every other queryable of ``keys.model(device)`` for its current model, retrying
    (a ``get`` right after start-up can return nothing, zenoh#2516) until some reply arrives.

    Malformed replies are logged and skipped. Every queryable is asked and no reply is merged
    away (``ConsolidationMode.NONE``): inference and oracle may hold different versions, and
    the caller wants the newest. Our own queryable is never asked (``Locality.REMOTE``).
    """
    selector = keys.model(device)
    for attempt in range(1, attempts + 1):
        replies = list(_replies(session, selector, timeout_s))
        announcements = []
        for payload in replies:
            try:
                announcements.append(decode(ModelAnnouncement, payload))
            except InvalidInputError as error:
                logger.warning("query %s: ignoring a malformed reply: %s", selector, error)
        if replies:
            return [a for a in announcements if a.device == device]
        if attempt < attempts and stop.wait(retry_interval_s):
            break
    logger.info("query %s: no reply after %d attempt(s)", selector, attempts)
    return []


def _replies(session: zenoh.Session, selector: str, timeout_s: float) -> Iterator[bytes]:
    try:
        for reply in session.get(
            selector,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            allowed_destination=zenoh.Locality.REMOTE,
            timeout=timeout_s,
        ):
            if reply.ok is not None:
                yield reply.ok.payload.to_bytes()
            elif reply.err is not None:
                logger.warning("query %s: error reply %s", selector, reply.err.payload)
    except zenoh.ZError as error:
        logger.info("query %s failed: %s", selector, error)
