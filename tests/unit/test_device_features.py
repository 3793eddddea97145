"""One device's clock rules in the standardiser: a restarted source starts a new timeline
after a run of EMG samples that keep time, a jump far ahead is refused, and after a silence a
new clock is adopted at once."""

from __future__ import annotations

import pytest

from orthosis.algorithm.methods import train
from orthosis.sim.simulated_subject import SimulatedSubject, calibration_recording
from orthosis.wire.keys import Modality
from orthosis.wire.messages import FeatureVector, SensorMessage
from orthosis_services.bus import InputRejectedError
from orthosis_services.gateway.simulated_source import readings_of
from orthosis_services.gateway.sources import EmgReading, LabelReading, Reading
from orthosis_services.recordings.sensor_readings import reading_message
from orthosis_services.standardiser.device_features import DeviceFeatures

MS = 1_000_000


def feed(
    device: DeviceFeatures, readings: list[Reading], arrival_ns: int = 0
) -> tuple[list[FeatureVector], list[str]]:
    """Push readings as messages (seqs do not matter here); the ticks and notice kinds."""
    vectors: list[FeatureVector] = []
    notices: list[str] = []
    for reading in readings:
        if isinstance(reading, LabelReading):
            continue
        _, message = reading_message("d1", 0, reading)
        modality = Modality.EMG if isinstance(reading, EmgReading) else reading.modality
        assert isinstance(message, SensorMessage)
        outcome = device.sample(modality, message, arrival_ns)
        vectors += outcome.features
        notices += [notice.kind for notice in outcome.notices]
    return vectors, notices


def test_a_restarted_source_starts_a_new_timeline_after_a_run_of_emg_samples() -> None:
    model = train("sm-partial", calibration_recording(1, emg_kind="envelope"), seed=1)
    device = DeviceFeatures("d1", model, max_time_jump_ns=10_000 * MS)
    streams = SimulatedSubject(1).session(1.0)
    vectors, _ = feed(device, readings_of(streams))
    assert vectors[-1].seq == 98
    # The gateway restarts: its clock starts at 0 again. The first off-timeline EMG samples
    # are rejected; the fifth in a row that keeps time starts the new timeline.
    again = readings_of(SimulatedSubject(1).session(0.2))
    emg = [r for r in again if isinstance(r, EmgReading)]
    for reading in emg[:4]:
        with pytest.raises(InputRejectedError) as error:
            feed(device, [reading])
        assert error.value.reason == "time_went_backwards"
    restarted, notices = feed(device, [emg[4]])
    assert notices == ["stream_restarted"]
    rest = [r for r in again if r.sensor_time_ns > emg[4].sensor_time_ns]
    vectors, _ = feed(device, rest)
    assert vectors[0].seq == 9  # the first tick at which every modality has spoken again
    # A sample a minute ahead is refused: no burst of six thousand ticks.
    with pytest.raises(InputRejectedError) as error:
        feed(device, [EmgReading(60_000 * MS, "envelope", (1.0,) * 8)])
    assert error.value.reason == "time_jump"
    # After a silence longer than the resync interval, a new clock is adopted at once.
    _, notices = feed(device, [EmgReading(90_000 * MS, "envelope", (1.0,) * 8)], 2_000 * MS)
    assert notices == ["stream_restarted"]
    assert restarted == []
