"""Property: whatever order a recorder received them in, the sensor messages of an MCAP file
read back as exactly the ticks the batch feature stage computes from the same streams — the
offline side of "replay = live"."""

from __future__ import annotations

import datetime
import random
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from orthosis.features.feature_stage import FeatureSpec, SampleStream, assemble_features
from orthosis.wire import keys
from orthosis.wire.messages import EmgSample, MotorPositionSample, SensorMessage, encode
from orthosis_services.recorder.recording_file import RecordingFile, create_output
from orthosis_services.recordings.errors import RecordingsError
from orthosis_services.recordings.mcap_reader import read_mcap
from orthosis_services.recordings.mcap_recording import sensor_track, track_recording

DEVICE = "p1"
MS = 1_000_000


@st.composite
def streams(draw: st.DrawFn) -> tuple[list[int], list[list[float]], list[int], list[float]]:
    """Raw 8-channel EMG at strictly increasing times, motor at non-decreasing times."""
    emg_gaps = draw(st.lists(st.integers(1, 12), min_size=1, max_size=120))
    emg_times = list(np.cumsum(emg_gaps) * MS + draw(st.integers(0, 30)) * MS)
    emg = [
        [float(v) for v in draw(st.lists(st.integers(-128, 127), min_size=8, max_size=8))]
        for _ in emg_times
    ]
    motor_gaps = draw(st.lists(st.integers(0, 25), min_size=1, max_size=60))
    motor_times = list(np.cumsum(motor_gaps) * MS + draw(st.integers(0, 30)) * MS)
    motor = [float(draw(st.integers(-100, 5000))) for _ in motor_times]
    return [int(t) for t in emg_times], emg, [int(t) for t in motor_times], motor


@settings(max_examples=40, deadline=None)
@given(streams(), st.randoms(use_true_random=False))
def test_an_mcap_recording_reads_as_the_batch_feature_stage_of_its_streams(
    data: tuple[list[int], list[list[float]], list[int], list[float]], shuffle: random.Random
) -> None:
    emg_times, emg, motor_times, motor = data
    messages: list[tuple[str, SensorMessage]] = [
        (keys.sensor(DEVICE, keys.Modality.EMG),
         EmgSample(device=DEVICE, seq=i, sensor_time_ns=t, kind="raw", emg=v))
        for i, (t, v) in enumerate(zip(emg_times, emg, strict=True))
    ] + [
        (keys.sensor(DEVICE, keys.Modality.MOTOR),
         MotorPositionSample(device=DEVICE, seq=i, sensor_time_ns=t, motor_position_counts=v))
        for i, (t, v) in enumerate(zip(motor_times, motor, strict=True))
    ]  # fmt: skip
    shuffle.shuffle(messages)  # the order of arrival at a recorder is anyone's
    with tempfile.TemporaryDirectory() as folder:
        path, stream = create_output(
            output=Path(folder) / "p.mcap", directory=None, devices=[DEVICE],
            started=datetime.datetime.now(),
        )  # fmt: skip
        recording = RecordingFile(
            path, stream, chunk_size_bytes=4096, compression="zstd", metadata={}
        )
        for receive_ns, (key, message) in enumerate(messages):
            recording.write(
                key, type(message), encode(message), log_time_ns=receive_ns,
                publish_time_ns=message.sensor_time_ns, sequence=message.seq,
            )  # fmt: skip
        recording.finish({})
        track = sensor_track(read_mcap(path), DEVICE)
    spec = FeatureSpec(emg_kind="raw", motor=True)
    features, tick_times = assemble_features(
        spec,
        SampleStream(np.array(emg_times), np.array(emg)),
        motor=SampleStream(np.array(motor_times), np.array(motor)),
    )
    if tick_times.shape[0] == 0:
        with pytest.raises(RecordingsError, match="no 100 Hz tick"):
            track_recording(track, "p")
        return
    got = track_recording(track, "p")
    assert got.feature_names == spec.feature_names
    np.testing.assert_array_equal(got.tick_time_ns, tick_times)
    np.testing.assert_array_equal(got.features, features)
    assert got.labels is None
