"""The replay's progress on the terminal: a rich progress bar per device with ticks done,
the rate in ticks per second and in multiples of real time, and the time remaining."""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from orthosis_services.replay.mcap_source import RecordedSource

_REFRESH_S = 0.25


class ReplayProgress:
    """Polls the sources from its own thread (the gateway's threads never wait for it)."""

    def __init__(self, sources: Mapping[str, RecordedSource], console: Console | None = None):
        self._sources = sources
        self._stop = threading.Event()
        self._progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("EMG samples {task.fields[rate]:>7.0f}/s"),
            TextColumn("{task.fields[speed]:>6.1f}x real time"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=console or Console(stderr=True),
        )
        self._thread = threading.Thread(target=self._run, name="replay progress", daemon=True)

    def __enter__(self) -> ReplayProgress:
        self._progress.start()
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join()
        self._progress.stop()

    def _run(self) -> None:
        started = time.monotonic()
        tasks = {
            device: self._progress.add_task(device, total=source.total_emg, rate=0.0, speed=0.0)
            for device, source in self._sources.items()
        }
        while True:
            stopping = self._stop.wait(_REFRESH_S)
            elapsed = max(time.monotonic() - started, 1e-9)
            for device, source in self._sources.items():
                sensor_s = (source.emitted_time_ns - source.first_time_ns) / 1e9
                self._progress.update(
                    tasks[device],
                    completed=source.emitted_emg,
                    rate=source.emitted_emg / elapsed,
                    speed=sensor_s / elapsed,
                )
            if stopping:
                return
