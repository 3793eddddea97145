"""Tell systemd, by the sd_notify protocol, that a service serves (``READY=1``), that its own
loop still turns (``WATCHDOG=1``) and that it stops (``STOPPING=1``): one datagram each, to
the AF_UNIX socket named by ``$NOTIFY_SOCKET`` (a path, or ``@name`` for an abstract one).
Without ``$NOTIFY_SOCKET`` (``orthosis up``, a start by hand) nothing is sent.

The watchdog ping proves the service alive, not a thread: the service's loop beats
``LIVENESS`` each time it turns, and the notifier sends ``WATCHDOG=1`` every half of
``$WATCHDOG_USEC`` only if there was a beat since the last ping. A frozen or deadlocked loop
stops the pings, and systemd kills and restarts the service. ``LIVENESS`` is one per process
because systemd watches a process and a process runs one service; passing it through every
``serve`` signature would change every service's interface for that one fact.

Written by hand, not taken from PyPI: the protocol is one datagram per message. ``sdnotify``
has had no release since 2017 and swallows send errors. ``systemd-python`` and ``cysystemd``
build against libsystemd's headers. None of them gates the ping on a heartbeat, and that part
would be ours anyway.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager

logger = logging.getLogger(__name__)

NOTIFY_SOCKET = "NOTIFY_SOCKET"
WATCHDOG_USEC = "WATCHDOG_USEC"
WATCHDOG_PID = "WATCHDOG_PID"
# How soon READY=1 follows ``serving()`` and STOPPING=1 follows ``close()``.
POLL_S = 0.05


class Liveness:
    """What a service's own loop says about itself, read by the notifier's thread:
    ``serving()`` once it serves (its presence declared), ``beat()`` each time it turns."""

    def __init__(self) -> None:
        self._serving = threading.Event()
        self._beats = 0

    def serving(self) -> None:
        self.beat()
        self._serving.set()

    def beat(self) -> None:
        # Unlocked: two threads may lose an increment, never undo one; the notifier only asks
        # whether the count changed.
        self._beats += 1

    @property
    def beats(self) -> int:
        return self._beats

    def wait_serving(self, timeout_s: float) -> bool:
        return self._serving.wait(timeout_s)


LIVENESS = Liveness()
"""This process's service: its serving loop beats it."""


def notify_address(environment: Mapping[str, str]) -> str | None:
    """The socket address of ``$NOTIFY_SOCKET`` (``@name`` → abstract ``\\0name``), or None."""
    value = environment.get(NOTIFY_SOCKET, "")
    if not value:
        return None
    if value.startswith("@"):
        return "\0" + value[1:]
    if not value.startswith("/"):
        logger.warning("ignoring %s=%r: neither a path nor @name", NOTIFY_SOCKET, value)
        return None
    return value


def watchdog_interval_s(environment: Mapping[str, str], pid: int) -> float | None:
    """Half of ``$WATCHDOG_USEC``, in seconds, if the watchdog is for process ``pid``."""
    usec = environment.get(WATCHDOG_USEC)
    if usec is None:
        return None
    watched = environment.get(WATCHDOG_PID)
    try:
        if watched is not None and int(watched) != pid:
            return None  # systemd watches another process (we were started by it)
        interval_s = int(usec) / 2e6
    except ValueError:
        logger.warning("ignoring %s=%r, %s=%r", WATCHDOG_USEC, usec, WATCHDOG_PID, watched)
        return None
    return interval_s if interval_s > 0 else None


class SystemdNotifier:
    """A thread that tells systemd what ``liveness`` says: ``READY=1`` once it serves, then
    ``WATCHDOG=1`` each ``interval_s`` (None: no watchdog) in which it beat, and
    ``STOPPING=1`` once ``stop`` is set or ``close()`` is called."""

    def __init__(
        self, address: str, liveness: Liveness, stop: threading.Event, interval_s: float | None
    ) -> None:
        self._address = address
        self._liveness = liveness
        self._stop = stop
        self._interval_s = interval_s
        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._closed = threading.Event()
        self._stopping_sent = False
        self._thread = threading.Thread(target=self._run, name="systemd notify", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._closed.set()
        self._thread.join()
        self._say_stopping()
        self._socket.close()

    def _ending(self) -> bool:
        return self._stop.is_set() or self._closed.is_set()

    def _run(self) -> None:
        while not self._liveness.wait_serving(POLL_S):
            if self._ending():
                self._say_stopping()
                return
        # Counted before READY=1 goes: a beat made once systemd has it is a beat to ping for.
        seen = self._liveness.beats
        self._send("READY=1")
        interval_s = self._interval_s
        next_ping = time.monotonic() + (interval_s or 0.0)
        while not self._ending():
            now = time.monotonic()
            if interval_s is not None and now >= next_ping:
                beats = self._liveness.beats
                if beats != seen:
                    self._send("WATCHDOG=1")
                    seen = beats
                else:
                    logger.warning(
                        "the service's loop has not turned for %.1f s: no watchdog ping",
                        interval_s,
                    )
                next_ping += interval_s
                if next_ping <= now:  # fell behind (a loaded host): on from now, no burst
                    next_ping = now + interval_s
            timeout_s = POLL_S if interval_s is None else min(POLL_S, next_ping - now)
            self._stop.wait(max(timeout_s, 0.0))
        self._say_stopping()

    def _say_stopping(self) -> None:
        # Once: by the thread when ``stop`` is set, else by ``close()`` after the thread ended.
        if not self._stopping_sent:
            self._stopping_sent = True
            self._send("STOPPING=1")

    def _send(self, state: str) -> None:
        try:
            self._socket.sendto(state.encode(), self._address)
        except OSError as error:  # systemd gone or the socket wrong: the service goes on
            logger.warning("cannot send %s to %s: %s", state, self._address, error)


@contextmanager
def systemd_notifications(
    stop: threading.Event,
    liveness: Liveness = LIVENESS,
    environment: Mapping[str, str] = os.environ,
) -> Iterator[SystemdNotifier | None]:
    """Tell systemd about ``liveness`` while the block runs, ``STOPPING=1`` when ``stop`` is
    set or the block ends; None and nothing sent without ``$NOTIFY_SOCKET``."""
    address = notify_address(environment)
    if address is None:
        yield None
        return
    notifier = SystemdNotifier(
        address, liveness, stop, watchdog_interval_s(environment, os.getpid())
    )
    notifier.start()
    try:
        yield notifier
    finally:
        notifier.close()
