"""Which model versions an intent may name (``AcceptedModelVersions``: the current and the
previous one), and the intents held for the announcement of the next version.

An intent of the *next* version (exactly one above the current one) can overtake that
version's announcement: the two travel different paths at different priorities. Rejecting it
would make a lockstep gateway, which waits for the command of every tick, stall. So such an
intent is *held*, for at most the watchdog timeout from its arrival, and every intent arriving
after it is held behind it, so that intents are still handled in order. When the deadline of
the first held intent passes with its version still unknown, it is rejected
(``unknown_model_version``) and the ones behind it are looked at in turn. An intent of any
other unknown version is rejected at once, and at most ``MAX_HELD_INTENTS`` are held.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass

from orthosis.model.model_lineage import AcceptedModelVersions
from orthosis.wire.messages import IntentMessage
from orthosis_services.bus.notice import Notice
from orthosis_services.motor_bridge.behaviour import Rejection

MAX_HELD_INTENTS = 1024
"""At most this many intents wait for their model version (10 s of intents at 100 Hz)."""


@dataclass(frozen=True)
class HeldIntent:
    message: IntentMessage
    received_ns: int


class HeldIntents:
    """The intents of one device waiting for their model version, in arrival order."""

    def __init__(self, versions: AcceptedModelVersions, timeout_ns: int, timeout_s: float) -> None:
        self.versions = versions
        self._timeout_ns = timeout_ns
        self._timeout_s = timeout_s
        self._held: deque[HeldIntent] = deque()

    def __len__(self) -> int:
        return len(self._held)

    def may_wait(self, model_version: int) -> bool:
        """Whether an intent of ``model_version`` is accepted or may wait for it."""
        return model_version in self.versions.accepted or self.versions.is_next(model_version)

    def hold(self, message: IntentMessage, received_ns: int) -> Rejection | Notice | None:
        """Hold ``message``: a rejection if too many wait, the ``intents_held`` notice if it is
        the first to wait, else None."""
        if len(self._held) >= MAX_HELD_INTENTS:
            return Rejection(
                "too_many_held_intents",
                f"seq {message.seq}: {len(self._held)} intents already wait for model "
                f"version {self._held[0].message.model_version}",
                message.sensor_time_ns,
            )
        self._held.append(HeldIntent(message, received_ns))
        if len(self._held) > 1:
            return None
        return Notice(
            "intents_held",
            "info",
            f"holding seq {message.seq} for at most {self._timeout_s * 1e3:g} ms: its model "
            f"version {message.model_version} is not announced yet",
            {"seq": message.seq, "model_version": message.model_version},
        )

    def due(self, now_ns: int) -> Iterator[tuple[HeldIntent, Rejection | None]]:
        """Take held intents from the first on, while each is of an accepted version (None)
        or past its deadline (its ``unknown_model_version`` rejection); stop at the first that
        may still wait."""
        while self._held:
            first = self._held[0]
            version = first.message.model_version
            accepted = version in self.versions.accepted
            waited_ns = now_ns - first.received_ns
            if not accepted and self.versions.is_next(version) and waited_ns <= self._timeout_ns:
                return
            self._held.popleft()
            waited = f" within {waited_ns / 1e6:.0f} ms"
            yield first, None if accepted else self.unknown_version(first.message, waited)

    def unknown_version(self, message: IntentMessage, waited: str = "") -> Rejection:
        announced = f" (not announced{waited})" if waited else ""
        return Rejection(
            "unknown_model_version",
            f"model_version {message.model_version} of seq {message.seq} is not accepted"
            f"{announced}; accepting {sorted(self.versions.accepted) or 'none yet'}",
            message.sensor_time_ns,
        )
