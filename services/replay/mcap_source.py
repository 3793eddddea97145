"""A recorded device as a gateway ``SensorSource``: its sensor and label messages published
again in sensor-time order, with their recorded sensor times, optionally within a time range —
so a replay goes through exactly the gateway's publishing, pacing and lockstep path.

A damaged file can hold a message twice or out of order (chunks swapped, a stretch copied):
``recorded_out_of_order`` and ``without_duplicates`` say what, so that the replay reports it,
publishes each recorded message once and in sensor-time order, and the pipeline never sees
one sample twice under a new seq."""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterator

from orthosis_services.gateway.sources import EmgReading, Reading, SourceReport
from orthosis_services.recordings.mcap_reader import McapContents
from orthosis_services.recordings.mcap_recording import REPLAYED_TOPICS, SensorTrack
from orthosis_services.recordings.sensor_readings import reading_of


def recorded_out_of_order(contents: McapContents, device: str) -> list[str]:
    """Per replayed key of ``device``: the messages whose sensor time goes back in file order
    (a live recording of one key is in order: each key reaches the recorder in order)."""
    last: dict[str, tuple[int, int]] = {}
    backwards: dict[str, list[str]] = {}
    for index, message in enumerate(contents.messages):
        if message.device != device or message.topic not in REPLAYED_TOPICS:
            continue
        previous = last.get(message.key)
        if previous is not None and message.publish_time_ns < previous[0]:
            backwards.setdefault(message.key, []).append(
                f"message #{index} at sensor time {message.publish_time_ns} ns after "
                f"#{previous[1]} at {previous[0]} ns"
            )
        last[message.key] = (message.publish_time_ns, index)
    return [
        f"{contents.path}: {key}: {len(found)} message(s) recorded out of sensor-time order "
        f"(first: {found[0]}); replayed in sensor-time order"
        for key, found in sorted(backwards.items())
    ]


def without_duplicates(track: SensorTrack, name: str) -> tuple[SensorTrack, list[str]]:
    """``track`` with each message once: a second message of the same topic, seq and sensor
    time is a copy (the gateway would publish it again under a new seq), and is dropped."""
    seen: set[tuple[type, int, int]] = set()
    kept = []
    copies: dict[str, list[str]] = {}
    for message in track.messages:
        identity = (type(message), message.seq, message.sensor_time_ns)
        if identity in seen:
            copies.setdefault(type(message).__name__, []).append(
                f"seq {message.seq} at sensor time {message.sensor_time_ns} ns"
            )
            continue
        seen.add(identity)
        kept.append(message)
    notes = [
        f"{name}: device {track.device}: {len(found)} {kind} message(s) recorded more than "
        f"once (first: {found[0]}); each is replayed once"
        for kind, found in sorted(copies.items())
    ]
    return dataclasses.replace(track, messages=tuple(kept)), notes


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
