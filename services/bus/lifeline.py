"""A service must not outlive the launcher that started it unnoticed. The launcher holds the
write end of a pipe that no one writes to and hands every child its read end
(``ORTHOSIS_LIFELINE_FD``). When the launcher dies — even by kill -9, which leaves it no
time to stop anything — the kernel closes its end, the child's read returns end-of-file, and
the child stops as on SIGTERM, after ``ORTHOSIS_LIFELINE_GRACE_S`` seconds (so that the motor
bridge stops after the classifier, holding the motor, and the recorder last). A service
started by hand, with no lifeline in its environment, is not affected."""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Mapping

logger = logging.getLogger(__name__)

LIFELINE_FD = "ORTHOSIS_LIFELINE_FD"
LIFELINE_GRACE_S = "ORTHOSIS_LIFELINE_GRACE_S"


def watch_lifeline(
    stop: threading.Event, environment: Mapping[str, str] = os.environ
) -> threading.Thread | None:
    """Set ``stop`` once the lifeline in ``environment`` breaks (None: there is none)."""
    value = environment.get(LIFELINE_FD)
    if value is None:
        return None
    try:
        fd = int(value)
        grace_s = float(environment.get(LIFELINE_GRACE_S, "0"))
        os.fstat(fd)
    except (ValueError, OSError) as error:
        logger.warning("ignoring the lifeline %s=%r: %s", LIFELINE_FD, value, error)
        return None

    def watch() -> None:
        try:
            while os.read(fd, 64):
                pass  # nobody writes; anything read is ignored
        except OSError:
            pass  # a broken pipe says the same as end-of-file
        if stop.is_set():
            return
        logger.warning(
            "the launcher that started this service is gone: stopping in %.1f s", grace_s
        )
        stop.wait(grace_s)
        stop.set()

    thread = threading.Thread(target=watch, name="lifeline", daemon=True)
    thread.start()
    return thread
