"""Every process's resident memory over a soak, sampled from /proc, and its growth per hour:
the least-squares slope over the longest-lived instance of each service, its warm-up (the
first quarter of that instance's life) left out."""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import numpy as np

SAMPLE_INTERVAL_S = 5.0
_WARM_UP_FRACTION = 0.25
_MIN_SAMPLES = 6


def resident_mb(pid: int) -> float | None:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    for line in status.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return None  # a zombie has no memory left


class MemorySampler:
    """Samples the processes ``pids()`` names (service → pid) in a thread until ``close``."""

    def __init__(self, pids: Callable[[], dict[str, int]]) -> None:
        self._pids = pids
        self.samples: dict[tuple[str, int], list[tuple[float, float]]] = defaultdict(list)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="memory", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(10.0)

    def _run(self) -> None:
        while True:
            now = time.monotonic()
            for service, pid in self._pids().items():
                if (mb := resident_mb(pid)) is not None:
                    self.samples[(service, pid)].append((now, mb))
            if self._stop.wait(SAMPLE_INTERVAL_S):
                return

    def slopes_mb_per_hour(self) -> dict[str, dict[str, float]]:
        """Per service: the slope (MB/h), the span it was fitted over (s), the last RSS."""
        longest: dict[str, list[tuple[float, float]]] = {}
        for (service, _pid), series in self.samples.items():
            span = series[-1][0] - series[0][0]
            if service not in longest or span > longest[service][-1][0] - longest[service][0][0]:
                longest[service] = series
        figures = {}
        for service, series in sorted(longest.items()):
            start = series[0][0] + _WARM_UP_FRACTION * (series[-1][0] - series[0][0])
            kept = [(t, mb) for t, mb in series if t >= start]
            if len(kept) < _MIN_SAMPLES:
                continue
            times = np.array([t for t, _ in kept])
            values = np.array([mb for _, mb in kept])
            slope_per_s = float(np.polyfit(times - times[0], values, 1)[0])
            figures[service] = {
                "slope_mb_per_hour": slope_per_s * 3600.0,
                "fitted_over_s": float(times[-1] - times[0]),
                "rss_mb_last": float(values[-1]),
            }
        return figures
