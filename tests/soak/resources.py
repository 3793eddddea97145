"""Every process's resident memory and CPU time over a soak, sampled from /proc: memory's
growth per hour (the least-squares slope over the longest-lived instance of each service,
its warm-up, the first quarter of that instance's life, left out) and each service's share
of a core (all its instances), which tells whether the host had the CPU the soak asked of it."""

from __future__ import annotations

import os
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import numpy as np

SAMPLE_INTERVAL_S = 5.0
_WARM_UP_FRACTION = 0.25
_MIN_SAMPLES = 6
_CLOCK_TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def resident_mb(pid: int) -> float | None:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    for line in status.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return None  # a zombie has no memory left


def cpu_seconds(pid: int) -> float | None:
    """User plus system CPU time ``pid`` has used (``/proc/PID/stat``), None once it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    # The command name, in parentheses, may hold spaces: the fields start after its ')'.
    fields = stat.rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / _CLOCK_TICKS_PER_S  # utime, stime


class ResourceSampler:
    """Samples the processes ``pids()`` names (service → pid) in a thread until ``close``."""

    def __init__(self, pids: Callable[[], dict[str, int]]) -> None:
        self._pids = pids
        self.samples: dict[tuple[str, int], list[tuple[float, float]]] = defaultdict(list)
        self.cpu: dict[tuple[str, int], list[tuple[float, float]]] = defaultdict(list)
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
                if (used := cpu_seconds(pid)) is not None:
                    self.cpu[(service, pid)].append((now, used))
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

    def cpu_percent(self) -> dict[str, float]:
        """Per service: the CPU its instances used between their first and last samples, as a
        percentage of one core over the whole sampled span (so 200 % is all of two cores). An
        instance killed between samples loses its last interval's CPU: a slight undercount."""
        times = [t for series in self.cpu.values() for t, _ in series]
        if not times or max(times) <= min(times):
            return {}
        wall_s = max(times) - min(times)
        used: dict[str, float] = defaultdict(float)
        for (service, _pid), series in self.cpu.items():
            used[service] += series[-1][1] - series[0][1]
        return {service: 100.0 * s / wall_s for service, s in sorted(used.items())}
