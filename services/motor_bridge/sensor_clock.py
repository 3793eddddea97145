"""How old a tick is by the host's clock, from the sensor stream alone: the sensor clock's
offset to the host's monotonic clock is the smallest (arrival − sensor time) of the feature
ticks of the last ``window_s`` of sensor time (their fastest way here), and a tick's age is
``now − sensor time − offset``. Pure: times passed in.

It sees what sensor time alone cannot: a source that stalled and floods its backlog (each
tick is on time by sensor time, seconds late by the host's), and a bridge that was starved
of CPU (the messages it finally reads were stamped late on arrival, but their ticks are old).
The window follows a drifting device crystal; a sensor clock that goes back (a restarted
device or gateway) starts a new estimate."""

from __future__ import annotations

from collections import deque

DEFAULT_WINDOW_S = 10.0


class SensorClock:
    def __init__(self, window_s: float = DEFAULT_WINDOW_S) -> None:
        if window_s <= 0:
            raise ValueError(f"window_s must be positive, got {window_s}")
        self._window_ns = round(window_s * 1e9)
        # (sensor time, offset) with offsets strictly increasing: the front is the minimum.
        self._candidates: deque[tuple[int, int]] = deque()
        self._newest_ns: int | None = None

    def observe(self, sensor_time_ns: int, received_ns: int) -> None:
        """A feature tick of ``sensor_time_ns`` arrived at ``received_ns`` (monotonic)."""
        if self._newest_ns is not None and sensor_time_ns < self._newest_ns:
            self._candidates.clear()  # a restarted sensor clock: offsets of before are void
        self._newest_ns = sensor_time_ns
        offset = received_ns - sensor_time_ns
        while self._candidates and self._candidates[-1][1] >= offset:
            self._candidates.pop()
        self._candidates.append((sensor_time_ns, offset))
        while self._candidates[0][0] < sensor_time_ns - self._window_ns:
            self._candidates.popleft()

    @property
    def observed(self) -> bool:
        """Whether a feature tick was observed: before one, no age can be told."""
        return bool(self._candidates)

    def age_ns(self, sensor_time_ns: int, now_ns: int) -> int:
        """How long ago, by the host's clock, tick ``sensor_time_ns`` was sensed (beyond the
        fastest delivery seen); 0 before any tick was observed."""
        if not self._candidates:
            return 0
        return now_ns - sensor_time_ns - self._candidates[0][1]
