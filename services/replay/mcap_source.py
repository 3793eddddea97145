"""A recorded device as a gateway ``SensorSource``: its sensor and label messages published
again in recorded order, with their recorded sensor times, optionally within a time range —
so a replay goes through exactly the gateway's publishing, pacing and lockstep path."""

from __future__ import annotations

import threading
from collections.abc import Iterator

from orthosis_services.gateway.sources import EmgReading, Reading, SourceReport
from orthosis_services.recordings.mcap_recording import SensorTrack
from orthosis_services.recordings.sensor_readings import reading_of


class RecordedSource:
    """``start_s`` / ``end_s``: keep messages at ``start_s <= t − t₀ < end_s`` seconds after
    the track's first message. ``emitted_emg`` / ``emitted_time_ns`` tell the progress."""

    live = False

    def __init__(
        self,
        track: SensorTrack,
        *,
        name: str,
        start_s: float = 0.0,
        end_s: float | None = None,
    ) -> None:
        first = track.messages[0].sensor_time_ns if track.messages else 0
        start_ns = first + round(start_s * 1e9)
        end_ns = None if end_s is None else first + round(end_s * 1e9)
        self._readings = [
            reading_of(m)
            for m in track.messages
            if m.sensor_time_ns >= start_ns and (end_ns is None or m.sensor_time_ns < end_ns)
        ]
        self.total_emg = sum(isinstance(r, EmgReading) for r in self._readings)
        self.first_time_ns = self._readings[0].sensor_time_ns if self._readings else 0
        self.last_time_ns = self._readings[-1].sensor_time_ns if self._readings else 0
        self.emitted_emg = 0
        self.emitted_time_ns = self.first_time_ns
        span = (self.last_time_ns - self.first_time_ns) / 1e9
        self.description = (
            f"recorded {track.device} of {name} ({len(self._readings)} messages, {span:.2f} s)"
        )

    def readings(self, stop: threading.Event, report: SourceReport) -> Iterator[Reading]:
        for reading in self._readings:
            if stop.is_set():
                return
            yield reading
            # Counted once the gateway has taken (and so published) the reading.
            self.emitted_time_ns = reading.sensor_time_ns
            if isinstance(reading, EmgReading):
                self.emitted_emg += 1

    def close(self) -> None:
        """Nothing to release: the recording was read at start-up."""
