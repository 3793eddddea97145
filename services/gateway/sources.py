"""What the gateway publishes, independent of where it comes from: typed sensor readings of
one device in sensor-time order, and the ``SensorSource`` protocol every source implements."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal, Protocol

from orthosis.features.feature_stage import EmgKind
from orthosis.intents import Intent
from orthosis.wire.keys import Modality

Severity = Literal["info", "warning", "error"]


@dataclass(frozen=True)
class EmgReading:
    sensor_time_ns: int
    kind: EmgKind
    emg: tuple[float, ...]  # 8 channels


@dataclass(frozen=True)
class ScalarReading:
    """Motor position (counts), joint angle (rad) or fingertip pressure (N)."""

    sensor_time_ns: int
    modality: Modality  # MOTOR, IMU or PRESSURE
    value: float


@dataclass(frozen=True)
class LabelReading:
    """A ground-truth intent (recordings, calibration)."""

    sensor_time_ns: int
    intent: Intent


@dataclass(frozen=True)
class ButtonReading:
    """The device's emergency button: pressed or released (sent on change and repeated)."""

    sensor_time_ns: int
    pressed: bool


Reading = EmgReading | ScalarReading | LabelReading
"""A sensor or label sample: what recordings hold."""
DeviceReading = Reading | ButtonReading
"""What a source yields: a sample, or the device's button (a live device only)."""


class SourceReport(Protocol):
    """Where a source tells what the gateway should count, log and publish as events."""

    def problem(self, reason: str, text: str, *, count: int = 1) -> None:
        """Input the source could not use (a malformed line, lost frames)."""

    def notice(self, kind: str, text: str, *, severity: Severity = "info") -> None:
        """Something an operator should know: a device rebooted (info), its firmware holds
        the motor (warning), its port is gone (error)."""


class SensorSource(Protocol):
    """A device's sensors. ``readings`` yields in sensor-time order, a non-EMG reading before
    the EMG reading of the same time (the order the feature stage's tick rule assumes);
    it ends when a finite source is exhausted, and returns soon after ``stop`` is set.

    ``live`` sources (hardware) produce at their own pace: the gateway publishes them as they
    come and cannot hold them back, so lockstep pacing does not apply to them.
    """

    @property
    def live(self) -> bool: ...

    @property
    def description(self) -> str: ...

    def readings(self, stop: threading.Event, report: SourceReport) -> Iterator[DeviceReading]: ...

    def close(self) -> None: ...
