"""How the control plane judges whether inference confirmed a change: what an acknowledgement
(or an intent) of a device means for a config or model that waits, and the wait itself."""

from __future__ import annotations

import threading
from collections.abc import Callable

from orthosis.wire.messages import (
    AcknowledgedConfig,
    AcknowledgedModel,
    Acknowledgement,
    IntentMessage,
)
from orthosis_services.control_plane.errors import ChangeRejectedError, NotAcknowledgedError

ACKNOWLEDGING_SERVICE = "inference"

Observation = Acknowledgement | IntentMessage
Verdict = bool | str | None
"""True: confirmed; a string: refused for that reason; None: says nothing about it."""
Judge = Callable[[Observation], Verdict]


def judge_config(config_version: int) -> Judge:
    """The verdict on ``config_version``: inference applied it or a later one (its ack, or an
    intent already carrying it), or rejected that very version."""

    def judge(seen: Observation) -> Verdict:
        if isinstance(seen, IntentMessage):
            return seen.config_version >= config_version
        subject = seen.subject
        if seen.service != ACKNOWLEDGING_SERVICE or not isinstance(subject, AcknowledgedConfig):
            return None
        if seen.outcome == "applied":
            return subject.config_version >= config_version
        return seen.text if subject.config_version == config_version else None

    return judge


def judge_model(model_version: int, fingerprint: str) -> Judge:
    """The verdict on the model ``fingerprint`` deployed as ``model_version``: inference
    adopted that very model; or it rejected it; or it adopted another model of that version or
    a later one first (the oracle may announce its own update as the same next version)."""

    def judge(seen: Observation) -> Verdict:
        # Not intents: they name a version, not which model of that version runs.
        if isinstance(seen, IntentMessage) or seen.service != ACKNOWLEDGING_SERVICE:
            return None
        subject = seen.subject
        if not isinstance(subject, AcknowledgedModel) or subject.model_version < model_version:
            return None
        ours = subject.model_version == model_version and subject.fingerprint == fingerprint
        if seen.outcome == "rejected":
            return seen.text if ours else None
        if ours:
            return True
        return (
            f"it adopted another model as version {subject.model_version} first (an oracle "
            "update announced meanwhile?), so the deployed model is not in force; try again"
        )

    return judge


class Expectation:
    """Waits for the first observation of one device that ``judge`` judges. ``observe`` is
    safe from several threads (acknowledgements and intents arrive in different ones)."""

    def __init__(self, device: str, judge: Judge) -> None:
        self.device = device
        self._judge = judge
        self._lock = threading.Lock()
        self._done = threading.Event()
        self.refusal: str | None = None

    def observe(self, observation: Observation) -> None:
        with self._lock:
            if self._done.is_set():
                return
            verdict = self._judge(observation)
            if isinstance(verdict, str):
                self.refusal = verdict
                self._done.set()
            elif verdict:
                self._done.set()

    def wait(self, timeout_s: float, what: str) -> None:
        """Return once confirmed; ``ChangeRejectedError`` or ``NotAcknowledgedError``."""
        if not self._done.wait(timeout_s):
            raise NotAcknowledgedError(
                f"{ACKNOWLEDGING_SERVICE} of device {self.device!r} did not confirm {what} "
                f"within {timeout_s:g} s (is it running?)"
            )
        if self.refusal is not None:
            raise ChangeRejectedError(f"{ACKNOWLEDGING_SERVICE} refused {what}: {self.refusal}")
