"""The Myo's BLE protocol at the byte level, against Thalmic's myohw.h: UUIDs from the header's
base UUID bytes, commands byte for byte, the firmware version, and EMG notifications built
with ``struct`` decoded into samples with the counter's sensor time, losses and clock rule."""

from __future__ import annotations

import itertools
import struct
import uuid

import pytest
from hypothesis import given
from hypothesis import strategies as st

from orthosis_services.gateway.myo_protocol import (
    COMMAND_UUID,
    CONTROL_SERVICE_UUID,
    EMG_DATA_UUIDS,
    EMG_SERVICE_UUID,
    FIRMWARE_INFO_UUID,
    FIRMWARE_VERSION_UUID,
    NEVER_SLEEP,
    NORMAL_SLEEP,
    START_RAW_EMG,
    STOP_STREAMING,
    ClassifierMode,
    EmgDecoder,
    EmgMode,
    FirmwareVersion,
    ImuMode,
    MyoProtocolError,
    Vibration,
    decode_firmware_version,
    myo_uuid,
    set_mode_command,
    vibrate_command,
)

MS = 1_000_000
HOST_START_NS = 7_000 * MS  # any host monotonic time: sensor time must not depend on it

# myohw.h's MYO_SERVICE_BASE_UUID, byte for byte as the header lists it (little-endian).
MYOHW_BASE_UUID_BYTES = [
    0x42, 0x48, 0x12, 0x4A, 0x7F, 0x2C, 0x48, 0x47,
    0xB9, 0xDE, 0x04, 0xA9, 0x00, 0x00, 0x06, 0xD5,
]  # fmt: skip


def header_uuid(short_id: int) -> str:
    """The header's rule: put the short id into the base's two 0x00 bytes, read in network order."""
    raw = [*MYOHW_BASE_UUID_BYTES]
    raw[12:14] = short_id.to_bytes(2, "little")
    return str(uuid.UUID(bytes=bytes(reversed(raw))))


def notification(first: list[int], second: list[int]) -> bytes:
    """myohw_emg_data_t: sample1[8], sample2[8], int8."""
    return struct.pack("16b", *first, *second)


def ramp(start: int) -> list[int]:
    return [start + channel for channel in range(8)]


def test_uuids_follow_the_header_base_uuid() -> None:
    assert CONTROL_SERVICE_UUID == "d5060001-a904-deb9-4748-2c7f4a124842"  # the header's example
    shorts = {
        CONTROL_SERVICE_UUID: 0x0001, FIRMWARE_INFO_UUID: 0x0101, FIRMWARE_VERSION_UUID: 0x0201,
        COMMAND_UUID: 0x0401, EMG_SERVICE_UUID: 0x0005,
    }  # fmt: skip
    for full, short in shorts.items():
        assert full == header_uuid(short)
    assert list(EMG_DATA_UUIDS) == [header_uuid(s) for s in (0x0105, 0x0205, 0x0305, 0x0405)]
    with pytest.raises(ValueError, match="16-bit"):
        myo_uuid(0x10000)


def test_commands_byte_for_byte() -> None:
    # myohw_command_set_mode_t: command 0x01, payload_size 3, emg, imu, classifier mode.
    assert bytes([0x01, 0x03, 0x03, 0x00, 0x00]) == START_RAW_EMG
    assert bytes([0x01, 0x03, 0x00, 0x00, 0x00]) == STOP_STREAMING
    assert set_mode_command(EmgMode.FILTERED) == bytes([0x01, 0x03, 0x02, 0x00, 0x00])
    assert set_mode_command(EmgMode.RAW, ImuMode.RAW, ClassifierMode.ENABLED) == bytes(
        [0x01, 0x03, 0x03, 0x04, 0x01]
    )
    # myohw_command_set_sleep_mode_t: 0x09, payload 1, never_sleep 1 / normal 0.
    assert bytes([0x09, 0x01, 0x01]) == NEVER_SLEEP
    assert bytes([0x09, 0x01, 0x00]) == NORMAL_SLEEP
    # myohw_command_vibrate_t: 0x03, payload 1, type.
    assert vibrate_command(Vibration.SHORT) == bytes([0x03, 0x01, 0x01])
    assert vibrate_command(Vibration.LONG) == bytes([0x03, 0x01, 0x03])


def test_firmware_version() -> None:
    version = decode_firmware_version(struct.pack("<4H", 1, 5, 1970, 2))
    assert version == FirmwareVersion(major=1, minor=5, patch=1970, hardware_revision=2)
    assert str(version) == "1.5.1970 (hardware REV-D)"
    assert str(decode_firmware_version(struct.pack("<4H", 1, 2, 3, 9))) == "1.2.3 (hardware 9)"
    for length in (0, 7, 9, 20):
        with pytest.raises(MyoProtocolError, match=f"of {length} bytes: expected 8") as error:
            decode_firmware_version(bytes(length))
        assert error.value.reason == "wrong_length"


def test_a_rotation_gives_200_hz_samples_from_zero() -> None:
    decoder = EmgDecoder()
    times, values = [], []
    for k in range(8):  # two rotations, one notification every 10 ms
        first, second = ramp(-128 + 30 * k), ramp(120 - 30 * k)
        decoded = decoder.decode(k % 4, notification(first, second), HOST_START_NS + k * 10 * MS)
        assert (decoded.lost_samples, decoded.skipped_samples) == (0, 0)
        assert [r.kind for r in decoded.readings] == ["raw", "raw"]
        times += [r.sensor_time_ns for r in decoded.readings]
        values += [r.emg for r in decoded.readings]
        assert values[-2:] == [tuple(float(v) for v in first), tuple(float(v) for v in second)]
    assert times == [5 * MS * i for i in range(16)]
    assert values[0] == (-128.0, -127.0, -126.0, -125.0, -124.0, -123.0, -122.0, -121.0)
    assert values[1][-1] == 127.0
    assert decoder.total_lost_samples == decoder.total_skipped_samples == 0


def test_a_skipped_characteristic_is_two_lost_samples_each() -> None:
    decoder = EmgDecoder()
    got: list[tuple[int, int]] = []
    # 0, 1, 3 (lost: 2), 2 (lost: 0 and 1, across the wrap), 3.
    for k, index in enumerate([0, 1, 3, 2, 3]):
        decoded = decoder.decode(index, notification(ramp(0), ramp(1)), HOST_START_NS + k * MS)
        got.append((decoded.lost_samples, decoded.readings[0].sensor_time_ns // MS))
    assert got == [(0, 0), (0, 10), (2, 30), (4, 60), (0, 70)]
    assert decoder.total_lost_samples == 6


@pytest.mark.parametrize("length", [0, 8, 15, 17, 20])
def test_a_notification_of_the_wrong_length_is_refused_and_changes_nothing(length: int) -> None:
    decoder = EmgDecoder()
    decoder.decode(0, notification(ramp(0), ramp(0)), HOST_START_NS)
    with pytest.raises(MyoProtocolError, match=f"EmgData1 notification of {length} bytes") as error:
        decoder.decode(1, bytes(length), HOST_START_NS + 10 * MS)
    assert error.value.reason == "wrong_length"
    assert "expected 16 (two samples of 8 int8)" in str(error.value)
    decoded = decoder.decode(1, notification(ramp(0), ramp(0)), HOST_START_NS + 10 * MS)
    assert decoded.lost_samples == 0
    assert decoded.readings[0].sensor_time_ns == 10 * MS


@pytest.mark.parametrize("index", [-1, 4, 17])
def test_an_unknown_characteristic_is_refused(index: int) -> None:
    decoder = EmgDecoder()
    with pytest.raises(MyoProtocolError, match=f"characteristic index {index}") as error:
        decoder.decode(index, notification(ramp(0), ramp(0)), HOST_START_NS)
    assert error.value.reason == "unknown_characteristic"
    # Nothing was anchored by the refused notification.
    decoded = decoder.decode(2, notification(ramp(0), ramp(0)), HOST_START_NS + 500 * MS)
    assert decoded.readings[0].sensor_time_ns == 0


def feed(decoder: EmgDecoder, arrivals_ms: list[float], start: int = 0) -> list[int]:
    """One notification per arrival, in rotation; the first samples' sensor times in ms."""
    times = []
    for k, at in enumerate(arrivals_ms):
        decoded = decoder.decode((start + k) % 4, notification(ramp(0), ramp(0)),
                                 HOST_START_NS + round(at * MS))  # fmt: skip
        times.append(decoded.readings[0].sensor_time_ns // MS)
    return times


def test_a_host_stall_then_a_burst_moves_nothing() -> None:
    decoder = EmgDecoder()
    # 10 notifications on time, then 40 held back for 400 ms arrive at once, then on time.
    arrivals = [10.0 * k for k in range(10)] + [490.0] * 40 + [10.0 * k for k in range(50, 300)]
    times = feed(decoder, arrivals)
    assert times == [10 * k for k in range(300)]
    assert decoder.total_skipped_samples == 0


def test_a_lost_whole_rotation_is_caught_by_the_clock_rule() -> None:
    decoder = EmgDecoder()
    jitter = [0.0, 2.0, 7.0, 1.0]  # the link's; the smallest lag of the run is the loss
    on_time = [10.0 * k + jitter[k % 4] for k in range(20)]
    # Notifications 20..23 (a whole rotation, 8 samples, 40 ms) never arrive.
    later = [10.0 * k + jitter[k % 4] for k in range(24, 250)]
    times = feed(decoder, on_time + later)
    assert times[:20] == [10 * k for k in range(20)]
    # The counter does not see the loss, then lags 40 ms for the 1 s window, then moves on.
    behind = times[20:]
    assert behind[:100] == [10 * k for k in range(20, 120)]
    assert decoder.total_skipped_samples == 8
    assert behind[-1] == 10 * 249
    assert decoder.total_lost_samples == 0


def test_a_late_first_notification_does_not_hide_a_later_loss() -> None:
    decoder = EmgDecoder()
    # The first notification is 100 ms late (the link was still settling): the floor follows
    # the faster ones after it, so the rotation lost at 20..23 is still seen.
    arrivals = (
        [100.0] + [10.0 * k + 5 for k in range(1, 20)] + [10.0 * k + 5 for k in range(24, 250)]
    )
    times = feed(decoder, arrivals)
    assert times[:20] == [10 * k for k in range(20)]
    assert decoder.total_skipped_samples == 8
    assert times[-1] == 10 * 249


def test_an_armband_faster_than_200_hz_keeps_its_counter() -> None:
    decoder = EmgDecoder()
    times = feed(decoder, [9.9 * k for k in range(500)])  # 1 % fast: 50 ms ahead at the end
    assert times == [10 * k for k in range(500)]
    assert decoder.total_skipped_samples == 0


def test_an_armband_slower_than_200_hz_is_moved_on_in_whole_samples() -> None:
    decoder = EmgDecoder()
    times = feed(decoder, [10.1 * k for k in range(1_000)])  # 1 % slow
    assert all(b - a >= 10 for a, b in itertools.pairwise(times))
    assert decoder.total_skipped_samples > 0
    # Never more behind the host than the allowed lag (+ a window's worth of 1 % drift).
    assert 10.1 * 999 - times[-1] <= 30 + 10 + 5


def test_after_a_reconnection_the_gap_is_kept() -> None:
    decoder = EmgDecoder()
    assert feed(decoder, [0.0, 10.0]) == [0, 10]
    decoder.resume()
    # Back 2 s later, on any characteristic: a new rotation at the elapsed host time.
    decoded = decoder.decode(3, notification(ramp(0), ramp(0)), HOST_START_NS + 2_000 * MS)
    assert [r.sensor_time_ns // MS for r in decoded.readings] == [2_000, 2_005]
    assert decoded.lost_samples == 0
    assert feed(decoder, [2_010.0], start=0) == [2_010]
    decoder.resume()
    # Back at once (a host clock behind the counter): sensor time still goes on.
    decoded = decoder.decode(1, notification(ramp(0), ramp(0)), HOST_START_NS + 2_000 * MS)
    assert decoded.readings[0].sensor_time_ns // MS == 2_020


@given(
    st.lists(
        st.tuples(st.integers(0, 3), st.integers(0, 40), st.booleans()), min_size=1, max_size=200
    )
)
def test_sensor_time_always_increases_on_the_sample_grid(
    steps: list[tuple[int, int, bool]],
) -> None:
    decoder = EmgDecoder()
    index, host_ms, skipped = 0, 0, 0
    times: list[int] = []
    for skip, gap_ms, reconnect in steps:
        if reconnect:
            decoder.resume()  # a new rotation: where it starts is no loss
        elif times:
            skipped += skip
        index = (index + skip) % 4
        host_ms += gap_ms
        decoded = decoder.decode(
            index, notification(ramp(0), ramp(0)), HOST_START_NS + host_ms * MS
        )
        times += [r.sensor_time_ns for r in decoded.readings]
        index += 1
    assert all(t % (5 * MS) == 0 for t in times)
    assert all(b > a for a, b in itertools.pairwise(times))
    assert decoder.total_lost_samples == 2 * skipped
