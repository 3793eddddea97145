"""The simulated subject (``orthosis.simulation``) as a sensor source, streamed block by
block so that a free session can run for ever with constant memory."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import numpy as np

from orthosis.features import EmgKind
from orthosis.intents import Intent
from orthosis.keys import Modality
from orthosis.simulation import Script, SimulatedStreams, SimulatedSubject
from orthosis_services.gateway.sources import (
    EmgReading,
    LabelReading,
    Reading,
    ScalarReading,
    SourceReport,
)

BLOCK_S = 1.0


def readings_of(streams: SimulatedStreams) -> list[Reading]:
    """A block's samples as readings in sensor-time order, non-EMG before EMG at equal times
    (labels with the 100 Hz sensors)."""
    timed: list[tuple[int, int, Reading]] = []
    scalar_streams = (
        (Modality.MOTOR, streams.motor),
        (Modality.IMU, streams.joint_angle),
        (Modality.PRESSURE, streams.pressure),
    )
    for modality, stream in scalar_streams:
        for time_ns, value in zip(
            np.asarray(stream.times_ns).tolist(), np.asarray(stream.values).tolist(), strict=True
        ):
            timed.append((time_ns, 0, ScalarReading(time_ns, modality, value)))
    labels = streams.labels
    for time_ns, intent in zip(labels.tick_times_ns.tolist(), labels.intents.tolist(), strict=True):
        timed.append((time_ns, 0, LabelReading(time_ns, Intent(intent))))
    emg_times = np.asarray(streams.emg.times_ns).tolist()
    for time_ns, frame in zip(emg_times, np.asarray(streams.emg.values).tolist(), strict=True):
        timed.append((time_ns, 1, EmgReading(time_ns, streams.emg_kind, tuple(frame))))
    timed.sort(key=lambda item: (item[0], item[1]))  # stable: keeps the modality order
    return [reading for _, _, reading in timed]


class SimulatedSource:
    """Subject ``seed``'s session; endless unless ``duration_s`` is given (for the
    abbreviated script the default is the protocol's own length)."""

    live = False

    def __init__(
        self,
        seed: int,
        *,
        script: Script = "free",
        emg_kind: EmgKind = "envelope",
        duration_s: float | None = None,
    ) -> None:
        self._subject = SimulatedSubject(seed)
        self._generator = self._subject.generator(script=script, emg_kind=emg_kind)
        if duration_s is None and script == "abbreviated":
            duration_s = self._subject.abbreviated_duration_s
        self._remaining_ticks = None if duration_s is None else round(duration_s * 100)
        self.description = f"simulated subject {seed} ({script}, EMG {emg_kind})"

    def readings(self, stop: threading.Event, report: SourceReport) -> Iterator[Reading]:
        block_ticks = round(BLOCK_S * 100)
        while not stop.is_set():
            ticks = block_ticks
            if self._remaining_ticks is not None:
                if self._remaining_ticks <= 0:
                    return
                ticks = min(ticks, self._remaining_ticks)
                self._remaining_ticks -= ticks
            yield from readings_of(self._generator.next_block(ticks / 100))

    def close(self) -> None:
        """Nothing to release."""
