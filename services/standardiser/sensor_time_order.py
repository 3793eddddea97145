"""Puts one device's samples from several topics back into sensor-time order before the
feature stage, because topics arrive through separate subscriptions whose interleaving is
not the publisher's: the tick rule needs a non-EMG sample before the EMG of its time.

Pure logic. Samples wait in a heap until every modality has reached their time (the
watermark: each topic is in order, so nothing earlier can still come), then leave ordered by
(time, EMG last). A modality that falls silent must not stall the others: once it has been
more than ``lateness_ns`` of sensor time behind the newest sample for ``lateness_ns`` of
arrival (wall) time on end, it is stalled and the watermark ignores it. Both conditions
matter: in a replay at 10×, or after the process paused and one subscription's backlog is
handled before the others', a live topic is briefly far behind in sensor time — but only
for the few milliseconds its own backlog takes to arrive.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Sequence
from typing import Generic, NamedTuple, TypeVar

T = TypeVar("T")


class Released(NamedTuple, Generic[T]):
    modality: str
    time_ns: int
    item: T


class SensorTimeOrder(Generic[T]):
    """Reorders samples of ``modalities``; ``driver`` (EMG) sorts last among equal times and
    nothing is released before it has spoken (a tick needs it)."""

    def __init__(self, modalities: Sequence[str], lateness_ns: int, driver: str = "emg") -> None:
        if driver not in modalities:
            raise ValueError(f"driver {driver!r} is not among the modalities {modalities}")
        self._driver = driver
        self._lateness_ns = lateness_ns
        self._latest: dict[str, int | None] = dict.fromkeys(modalities)
        self._behind_since: dict[str, int | None] = dict.fromkeys(modalities)
        self._newest: int | None = None
        self._heap: list[tuple[int, int, int, str, T]] = []
        self._order = itertools.count()
        self.stalled: frozenset[str] = frozenset()

    def __len__(self) -> int:
        return len(self._heap)

    def add(self, modality: str, time_ns: int, item: T, arrival_ns: int) -> list[Released[T]]:
        """Take one sample that arrived at ``arrival_ns`` (monotonic; times per modality
        never decrease: the caller checks) and return what can now leave, in order."""
        if modality not in self._latest:
            raise ValueError(f"modality {modality!r} is not aligned here")
        rank = 1 if modality == self._driver else 0
        heapq.heappush(self._heap, (time_ns, rank, next(self._order), modality, item))
        previous = self._latest[modality]
        self._latest[modality] = time_ns if previous is None else max(previous, time_ns)
        newest = time_ns if self._newest is None else max(self._newest, time_ns)
        self._newest = newest
        bound = newest - self._lateness_ns
        for name, latest in self._latest.items():
            if latest is not None and latest >= bound:
                self._behind_since[name] = None
            elif self._behind_since[name] is None:
                self._behind_since[name] = arrival_ns
        if self._latest[self._driver] is None:
            # Before the first EMG nothing can leave. If it keeps us waiting, only the latest
            # samples can matter: keep memory bounded.
            if self._is_stalled(self._driver, arrival_ns):
                while self._heap and self._heap[0][0] < bound:
                    heapq.heappop(self._heap)
            return []
        self.stalled = frozenset(m for m in self._latest if self._is_stalled(m, arrival_ns))
        if self._driver in self.stalled:
            limit: int | None = bound  # no ticks without EMG: just keep the others moving
        else:
            live = [t for m, t in self._latest.items() if m not in self.stalled]
            limit = None if None in live else min(t for t in live if t is not None)
        released: list[Released[T]] = []
        while limit is not None and self._heap and self._heap[0][0] <= limit:
            time, _, _, name, value = heapq.heappop(self._heap)
            released.append(Released(name, time, value))
        return released

    def _is_stalled(self, modality: str, now_ns: int) -> bool:
        since = self._behind_since[modality]
        return since is not None and now_ns - since >= self._lateness_ns
