"""Asks the model queryables of one device (inference and oracle both serve ``keys.model``) for
the versions they run, in a background thread, and hands the newest to the bridge's worker.

A default ``get`` returns one arbitrary reply, possibly the older of two versions, so every
queryable is asked (``model_source.fetch_announcements``). The two newest versions — the two a
bridge accepts — are offered oldest first to a reply mailbox of the inbox, where the worker
validates them and takes each only if it is newer than what it knows by then.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable

import zenoh

from orthosis.wire import keys
from orthosis.wire.messages import ModelAnnouncement, encode
from orthosis_services.bus import Subscription
from orthosis_services.bus.model_source import fetch_announcements

NEWEST_VERSIONS = 2  # the current and the previous version are accepted


def newest_versions(
    announcements: Iterable[ModelAnnouncement], count: int = NEWEST_VERSIONS
) -> list[ModelAnnouncement]:
    """One announcement per version, of the ``count`` newest versions, oldest first."""
    by_version = {a.model_version: a for a in announcements}
    return [by_version[v] for v in sorted(by_version)[-count:]]


class ModelVersionQuery:
    """At most one query at a time for ``device``; its replies go to ``replies``."""

    def __init__(
        self,
        session: zenoh.Session,
        device: str,
        replies: Subscription[ModelAnnouncement],
        *,
        stop: threading.Event,
    ) -> None:
        self.device = device
        self._session = session
        self._replies = replies
        self._stop = stop
        self._thread: threading.Thread | None = None

    def start(self, *, attempts: int, retry_interval_s: float) -> bool:
        """Start a query unless one is running (call from one thread); whether one started."""
        if self._thread is not None and self._thread.is_alive():
            return False
        self._thread = threading.Thread(
            target=self._run,
            args=(attempts, retry_interval_s),
            name=f"model query {self.device}",
            daemon=True,
        )
        self._thread.start()
        return True

    def join(self, timeout_s: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _run(self, attempts: int, retry_interval_s: float) -> None:
        announcements = fetch_announcements(
            self._session,
            self.device,
            stop=self._stop,
            attempts=attempts,
            retry_interval_s=retry_interval_s,
        )
        for announcement in newest_versions(announcements):
            self._replies.offer(keys.model(self.device), encode(announcement))
