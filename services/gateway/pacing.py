"""When the gateway publishes a reading: paced against the wall clock (optionally faster or
slower), as fast as possible, or — lockstep — with at most ``window`` ticks whose motor
command has not been seen yet, so a replay through the services is complete and
deterministic.

Why a window is still exact: inference processes tick T only after the oracle's status of
tick T−1 and the model it names (``inference.oracle_barrier``), so ticks queued at inference
wait their turn; the window only bounds how many are queued, keeping every queue on the path
far below its capacity (Zenoh's DROP never fires, nothing is lost). A window of 1 is the
strict one-tick-at-a-time handshake.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS


class RealtimePacer:
    """Sensor time ``t`` is due at ``origin + (t − t₀) / speed`` of the monotonic clock,
    where ``t₀`` is the first reading's time: a slow publisher catches up, never drifts."""

    def __init__(self, speed: float = 1.0, clock_s: Callable[[], float] = time.monotonic) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be positive, got {speed}")
        self._speed = speed
        self._clock_s = clock_s
        self._origin: tuple[int, float] | None = None

    def wait_until_due(self, sensor_time_ns: int, stop: threading.Event) -> bool:
        """Block until the reading is due; False if ``stop`` was set meanwhile."""
        if self._origin is None:
            self._origin = (sensor_time_ns, self._clock_s())
        first_ns, origin_s = self._origin
        delay_s = origin_s + (sensor_time_ns - first_ns) / 1e9 / self._speed - self._clock_s()
        if delay_s > 0:
            return not stop.wait(delay_s)
        return not stop.is_set()


class AsapPacer:
    """No waiting: the publisher's own speed is the limit (lossy topics may then drop at a
    slow subscriber; use lockstep for a replay that must be complete)."""

    def wait_until_due(self, sensor_time_ns: int, stop: threading.Event) -> bool:
        return not stop.is_set()


def completed_tick(emg_time_ns: int) -> int:
    """The last tick an EMG sample at ``emg_time_ns`` completes in the feature stage (EMG
    drives the ticks: every tick with ``T ≤ t`` is emitted when it arrives)."""
    return emg_time_ns // TICK_PERIOD_NS


class LockstepGate:
    """Tracks the highest motor-command seq seen and waits until few enough ticks are in
    flight.

    ``dispatch(timeout_s)`` handles the inbox (it calls ``seen`` for each command); the gate
    calls it until the command it waits for arrives, the deadline passes, or ``stop`` is set.
    After the EMG reading that completes tick T it waits for the command of tick
    ``T − window + 1`` (``awaited_tick``), so at most ``window`` ticks are unanswered.
    """

    def __init__(
        self,
        dispatch: Callable[[float], object],
        timeout_s: float,
        clock_s: Callable[[], float] = time.monotonic,
        *,
        window: int = 1,
    ) -> None:
        if window < 1:
            raise ValueError(f"lockstep window must be at least 1 tick, got {window}")
        self._dispatch = dispatch
        self.timeout_s = timeout_s
        self.window = window
        self._clock_s = clock_s
        self.highest_seq = -1
        self.waited_tick = -1

    def seen(self, seq: int) -> None:
        self.highest_seq = max(self.highest_seq, seq)

    def awaited_tick(self, emg_time_ns: int) -> int:
        """The tick whose command must be seen before the next reading goes out."""
        return completed_tick(emg_time_ns) - self.window + 1

    def needs_wait(self, emg_time_ns: int) -> bool:
        return self.awaited_tick(emg_time_ns) > self.waited_tick

    def wait_for(self, tick: int, stop: threading.Event) -> bool | None:
        """True once a command with seq ≥ ``tick`` was seen, False on timeout, None if
        stopped. A later seq counts too: it means the tick was processed."""
        deadline = self._clock_s() + self.timeout_s
        while self.highest_seq < tick:
            if stop.is_set():
                return None
            remaining = deadline - self._clock_s()
            if remaining <= 0:
                return False
            self._dispatch(min(remaining, 0.05))
        self.waited_tick = tick
        return True
