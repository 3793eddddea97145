"""Stopping a service on SIGTERM: the stop event is set, and the handlers in force before
are restored afterwards."""

from __future__ import annotations

import os
import signal
import threading

from orthosis_services import bus


def test_sigterm_sets_the_stop_event_and_handlers_are_restored() -> None:
    before = signal.getsignal(signal.SIGTERM)
    stop = threading.Event()
    with bus.stop_on_signals(stop):
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(5.0)
    assert signal.getsignal(signal.SIGTERM) is before
