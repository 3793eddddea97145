"""The motor bridge's estimate of a tick's age by the host's clock (``sensor_clock``)."""

from __future__ import annotations

import pytest

from orthosis_services.motor_bridge.sensor_clock import SensorClock

MS = 1_000_000


def test_the_age_is_beyond_the_fastest_delivery() -> None:
    clock = SensorClock()
    for tick, delay_ms in enumerate([5, 2, 7, 3]):
        clock.observe(tick * 10 * MS, tick * 10 * MS + delay_ms * MS)
    assert clock.age_ns(30 * MS, 35 * MS) == 3 * MS  # 5 ms after it, 2 ms the fastest


def test_nothing_observed_means_no_age() -> None:
    assert SensorClock().age_ns(0, 10**12) == 0


def test_a_drifting_clock_is_followed_through_the_window() -> None:
    clock = SensorClock(window_s=1.0)
    clock.observe(0, 1 * MS)  # the fastest ever, but 2 s of sensor time ago below
    for tick in range(1, 201):  # the device's crystal is slow: 1 ms more delay per tick
        sensor = tick * 10 * MS
        clock.observe(sensor, sensor + (1 + tick) * MS)
    # Only the last second of ticks counts: the fastest of them (sensed at 1 s) arrived
    # 101 ms late; the first tick's 1 ms no longer does.
    assert clock.age_ns(2_000 * MS, 2_000 * MS + 201 * MS) == 100 * MS


def test_a_sensor_clock_that_goes_back_starts_again() -> None:
    clock = SensorClock()
    clock.observe(500_000 * MS, 500_000 * MS + 2 * MS)
    clock.observe(10 * MS, 900_000 * MS)  # a restarted device counts from zero
    assert clock.age_ns(10 * MS, 900_000 * MS) == 0


def test_the_window_must_be_positive() -> None:
    with pytest.raises(ValueError, match="window_s"):
        SensorClock(window_s=0)
