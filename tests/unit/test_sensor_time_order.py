"""The standardiser's sensor-time order: samples of several modalities are released in
sensor-time order once every modality has caught up, and a silent one holds the others back
by the allowed lateness at most."""

from __future__ import annotations

import pytest

from orthosis_services.standardiser.sensor_time_order import SensorTimeOrder


@pytest.fixture
def aligner() -> SensorTimeOrder[str]:
    return SensorTimeOrder(["emg", "motor", "imu"], lateness_ns=100)


def test_the_aligner_releases_in_sensor_time_order_once_every_modality_has_caught_up(
    aligner: SensorTimeOrder[str],
) -> None:
    assert aligner.add("emg", 0, "e0", 0) == []  # motor and imu at 0 may still come
    assert aligner.add("imu", 0, "i0", 1) == []
    assert [r.item for r in aligner.add("motor", 10, "m10", 2)] == ["i0", "e0"]
    assert aligner.add("imu", 10, "i10", 3) == []
    assert [r.item for r in aligner.add("emg", 20, "e20", 4)] == ["m10", "i10"]
    assert [r.item for r in aligner.add("motor", 20, "m20", 5)] == []
    assert [r.item for r in aligner.add("imu", 20, "i20", 6)] == ["m20", "i20", "e20"]
    assert len(aligner) == 0
    assert aligner.stalled == frozenset()


def test_a_modality_behind_but_not_silent_is_waited_for(aligner: SensorTimeOrder[str]) -> None:
    # A fast replay: imu's subscription lags 500 ns of sensor time but only 5 ns of wall time.
    for t in range(0, 500, 10):
        aligner.add("motor", t, f"m{t}", t // 100)
        aligner.add("emg", t, f"e{t}", t // 100)
    assert aligner.stalled == frozenset()
    released = aligner.add("imu", 490, "i490", 5)
    assert [r.item for r in released][-3:] == ["m490", "i490", "e490"]
    assert len(released) == 101


def test_a_silent_modality_holds_the_others_back_by_the_lateness_at_most(
    aligner: SensorTimeOrder[str],
) -> None:
    aligner.add("imu", 0, "i0", 0)
    for t in (0, 50, 150):  # at 150 imu is behind, but only just
        aligner.add("motor", t, f"m{t}", t)
        aligner.add("emg", t, f"e{t}", t)
    assert aligner.stalled == frozenset()
    # Behind for 100 of arrival time: stalled, and the watermark leaves it out.
    released = aligner.add("motor", 200, "m200", 250)
    assert [r.item for r in released] == ["m50", "e50", "m150", "e150"]
    assert aligner.stalled == frozenset({"imu"})
    assert aligner.add("imu", 200, "i200", 251) == []  # it is back, and waited for again
    assert aligner.stalled == frozenset()
    assert [r.item for r in aligner.add("emg", 200, "e200", 252)] == ["m200", "i200", "e200"]
