"""What a calibration makes of the samples it received: the feature stage of the live
standardiser on the tick grid, each tick labelled by the cue in force, only from the first
cue to the end of the last step; too little of a class is refused with the counts."""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import pytest

from orthosis.errors import InvalidInputError
from orthosis.features.feature_stage import EmgKind, FeatureSpec, SampleStream, assemble_features
from orthosis.intents import Intent
from orthosis.wire.messages import EmgSample, Message, MotorPositionSample
from orthosis_services.bus import InputRejectedError, Received
from orthosis_services.control_plane.calibration_capture import CueMark, SensorCapture

MS = 1_000_000
M = TypeVar("M", bound=Message)


def received(message: M) -> Received[M]:
    return Received("orthosis/d1/x", "x", "d1", message, 0)


def emg(seq: int, time_ns: int, kind: EmgKind = "envelope") -> EmgSample:
    return EmgSample(device="d1", seq=seq, sensor_time_ns=time_ns, kind=kind,
                     emg=[float(seq % 5 + c) for c in range(8)])  # fmt: skip


def filled(seconds: float) -> SensorCapture:
    capture = SensorCapture()
    for seq in range(round(seconds * 50)):  # envelope EMG at 50 Hz, motor at 100 Hz
        capture.on_emg(received(emg(seq, seq * 20 * MS)))
    for seq in range(round(seconds * 100)):
        motor = MotorPositionSample(device="d1", seq=seq, sensor_time_ns=seq * 10 * MS,
                                    motor_position_counts=float(seq))  # fmt: skip
        capture.on_motor(received(motor))
    return capture


def test_ticks_are_labelled_by_the_cue_in_force_between_first_cue_and_last_end() -> None:
    capture = filled(6.0)
    cues = [
        CueMark(1_000 * MS, 1_500 * MS, Intent.RELAX),
        CueMark(2_500 * MS, 1_000 * MS, Intent.OPEN),
        CueMark(3_500 * MS, 1_000 * MS, Intent.CLOSE),
    ]
    recording = capture.recording("r", cues)
    assert recording.feature_names == FeatureSpec(motor=True).feature_names
    assert recording.tick_time_ns[0] == 1_000 * MS
    assert recording.tick_time_ns[-1] == 4_490 * MS
    assert recording.labels is not None
    counts = np.bincount(recording.labels, minlength=3).tolist()
    assert counts == [150, 100, 100]
    # The same features as the batch feature stage on the same samples.
    times = np.arange(300, dtype=np.int64) * 20 * MS
    values = np.array([[float(s % 5 + c) for c in range(8)] for s in range(300)])
    motor_times = np.arange(600, dtype=np.int64) * 10 * MS
    features, ticks = assemble_features(
        FeatureSpec(motor=True), SampleStream(times, values),
        motor=SampleStream(motor_times, motor_times.astype(np.float64) / (10 * MS)),
    )  # fmt: skip
    inside = (ticks >= 1_000 * MS) & (ticks < 4_500 * MS)
    np.testing.assert_array_equal(recording.features, features[inside])


def test_too_little_of_a_class_is_refused_with_the_counts() -> None:
    capture = filled(3.0)
    cues = [CueMark(0, 2_000 * MS, Intent.RELAX), CueMark(2_000 * MS, 300 * MS, Intent.OPEN)]
    with pytest.raises(InvalidInputError, match=r"open 30, close 0"):
        capture.recording("r", cues)


def test_no_emg_is_refused_and_a_changed_emg_kind_is_rejected() -> None:
    with pytest.raises(InvalidInputError, match="no EMG"):
        SensorCapture().recording("r", [CueMark(0, MS, Intent.RELAX)])
    capture = SensorCapture()
    capture.on_emg(received(emg(0, 0)))
    with pytest.raises(InputRejectedError):
        capture.on_emg(received(emg(1, 20 * MS, kind="raw")))


def test_the_sensor_clock_estimate_is_on_the_tick_grid() -> None:
    capture = SensorCapture()
    assert capture.sensor_time_now_ns() == 0
    capture.on_emg(received(emg(0, 1_234 * MS)))
    estimate = capture.sensor_time_now_ns()
    assert estimate % (10 * MS) == 0
    assert estimate >= 1_234 * MS
