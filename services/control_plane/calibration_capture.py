"""What a calibration records: the device's sensor samples as they arrive (with the device's
sensor clock estimated from them) and, at the end, the labelled recording they make on the
100 Hz tick grid — the same feature stage
(``orthosis.features.feature_stage.assemble_features``) the live standardiser runs, labelled
by the cue in force at each tick."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis.errors import InvalidInputError
from orthosis.features.feature_stage import EmgKind, FeatureSpec, SampleStream, assemble_features
from orthosis.intents import Intent
from orthosis.recording import Recording
from orthosis.wire.keys import Modality
from orthosis.wire.messages import EmgSample, JointAngleSample, MotorPositionSample, PressureSample
from orthosis_services.bus import InputRejectedError, Received

# Fewer ticks than this of a class (0.5 s) cannot train its discriminant.
MIN_TICKS_PER_CLASS = 50


@dataclass
class _Scalars:
    times_ns: list[int] = field(default_factory=list)
    values: list[float] = field(default_factory=list)

    def stream(self) -> SampleStream | None:
        if not self.times_ns:
            return None
        order = np.argsort(np.asarray(self.times_ns, dtype=np.int64), kind="stable")
        times = np.asarray(self.times_ns, dtype=np.int64)[order]
        return SampleStream(times, np.asarray(self.values, dtype=np.float64)[order])


@dataclass(frozen=True)
class CueMark:
    """A cue given at ``sensor_time_ns`` whose step lasts ``duration_ns``, labelled ``label``."""

    sensor_time_ns: int
    duration_ns: int
    label: Intent


class SensorCapture:
    """Sensor samples of one device, fed by the inbox handlers (one thread)."""

    def __init__(self) -> None:
        self._emg_times: list[int] = []
        self._emg_values: list[list[float]] = []
        self._emg_kind: EmgKind | None = None
        self._scalars = {m: _Scalars() for m in (Modality.MOTOR, Modality.IMU, Modality.PRESSURE)}
        self._lock = threading.Lock()
        self._latest: tuple[int, int] | None = None  # (sensor ns, monotonic ns received)
        self.first_emg = threading.Event()

    def on_emg(self, received: Received[EmgSample]) -> None:
        message = received.message
        if self._emg_kind is not None and message.kind != self._emg_kind:
            raise InputRejectedError(
                "emg_kind_changed", f"EMG kind {message.kind} after {self._emg_kind} samples"
            )
        self._emg_kind = message.kind
        self._emg_times.append(message.sensor_time_ns)
        self._emg_values.append(list(message.emg))
        with self._lock:
            if self._latest is None or message.sensor_time_ns > self._latest[0]:
                self._latest = (message.sensor_time_ns, received.received_ns)
        self.first_emg.set()

    def on_motor(self, received: Received[MotorPositionSample]) -> None:
        message = received.message
        self._scalar(Modality.MOTOR, message.sensor_time_ns, message.motor_position_counts)

    def on_joint_angle(self, received: Received[JointAngleSample]) -> None:
        self._scalar(
            Modality.IMU, received.message.sensor_time_ns, received.message.joint_angle_rad
        )

    def on_pressure(self, received: Received[PressureSample]) -> None:
        self._scalar(
            Modality.PRESSURE, received.message.sensor_time_ns, received.message.pressure_n
        )

    def _scalar(self, modality: Modality, time_ns: int, value: float) -> None:
        scalars = self._scalars[modality]
        scalars.times_ns.append(time_ns)
        scalars.values.append(value)

    def sensor_time_now_ns(self) -> int:
        """The device's sensor clock now, on the tick grid (rounded up): the newest EMG time
        plus the time since it arrived. The device's clock runs at the rate of ours."""
        with self._lock:
            latest = self._latest
        if latest is None:
            return 0
        sensor_ns, received_ns = latest
        estimate = sensor_ns + max(time.monotonic_ns() - received_ns, 0)
        return -(-estimate // TICK_PERIOD_NS) * TICK_PERIOD_NS

    def recording(self, name: str, cues: list[CueMark]) -> Recording:
        """The labelled recording from the first cue to the end of the last step.

        ``InvalidInputError`` when it cannot train a model: no EMG, or a class with fewer
        than ``MIN_TICKS_PER_CLASS`` ticks."""
        if not self._emg_times or self._emg_kind is None:
            raise InvalidInputError("no EMG samples arrived from the device during calibration")
        if not cues:
            raise InvalidInputError("no cue was given")
        times = np.asarray(self._emg_times, dtype=np.int64)
        order = np.argsort(times, kind="stable")
        times = times[order]
        keep = np.concatenate([[True], np.diff(times) > 0])  # a resent sample: keep the first
        emg = SampleStream(times[keep], np.asarray(self._emg_values, dtype=np.float64)[order][keep])
        held = {m: s.stream() for m, s in self._scalars.items()}
        spec = FeatureSpec(
            emg_kind=self._emg_kind,
            motor=held[Modality.MOTOR] is not None,
            joint_angle=held[Modality.IMU] is not None,
            pressure=held[Modality.PRESSURE] is not None,
        )
        features, tick_times = assemble_features(
            spec,
            emg,
            motor=held[Modality.MOTOR],
            joint_angle=held[Modality.IMU],
            pressure=held[Modality.PRESSURE],
        )
        starts = np.asarray([cue.sensor_time_ns for cue in cues], dtype=np.int64)
        end = cues[-1].sensor_time_ns + cues[-1].duration_ns
        inside = (tick_times >= starts[0]) & (tick_times < end)
        tick_times, features = tick_times[inside], features[inside]
        step = np.searchsorted(starts, tick_times, side="right") - 1
        labels = np.asarray([int(cue.label) for cue in cues], dtype=np.int8)[step]
        counts = {intent: int(np.sum(labels == int(intent))) for intent in Intent}
        short = [f"{i.name.lower()} {n}" for i, n in counts.items() if n < MIN_TICKS_PER_CLASS]
        if short:
            raise InvalidInputError(
                f"too little data to train on: ticks per class {', '.join(short)} (need "
                f"{MIN_TICKS_PER_CLASS} of each; {tick_times.shape[0]} ticks in all)"
            )
        return Recording(
            name=name,
            tick_time_ns=tick_times,
            features=features,
            feature_names=spec.feature_names,
            labels=labels,
        )
