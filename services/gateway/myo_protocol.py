"""The Myo armband's Bluetooth LE protocol, after Thalmic Labs' published ``myohw.h``: the GATT
layout, the commands as bytes, and the decoder that turns EMG notifications into raw EMG
readings with a sensor time the armband itself never sends. Pure: no Bluetooth stack here."""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

from orthosis.errors import OrthosisError
from orthosis_services.gateway.sources import EmgReading

# --- the GATT layout ---------------------------------------------------------------------

# myohw.h's MYO_SERVICE_BASE_UUID; a 16-bit short id replaces "0000" after "d506".
_BASE_UUID = "d506{:04x}-a904-deb9-4748-2c7f4a124842"


def myo_uuid(short_id: int) -> str:
    """The full 128-bit UUID of a Myo service or characteristic (``0x0401`` → command)."""
    if not 0 <= short_id <= 0xFFFF:
        raise ValueError(f"short_id must be a 16-bit value, got {short_id:#x}")
    return _BASE_UUID.format(short_id)


CONTROL_SERVICE_UUID = myo_uuid(0x0001)
FIRMWARE_INFO_UUID = myo_uuid(0x0101)  # read: serial number, unlock pose, SKU… (20 bytes)
FIRMWARE_VERSION_UUID = myo_uuid(0x0201)  # read: major, minor, patch, hardware revision
COMMAND_UUID = myo_uuid(0x0401)  # write: the commands below
EMG_SERVICE_UUID = myo_uuid(0x0005)
# EmgData0..3, notify only. The armband sends on them in turn, 0, 1, 2, 3, 0, …
EMG_DATA_UUIDS: tuple[str, ...] = tuple(
    myo_uuid(short) for short in (0x0105, 0x0205, 0x0305, 0x0405)
)

EMG_CHANNELS = 8
SAMPLES_PER_NOTIFICATION = 2  # myohw_emg_data_t: sample1[8], sample2[8], int8
NOTIFICATION_BYTES = SAMPLES_PER_NOTIFICATION * EMG_CHANNELS
EMG_RATE_HZ = 200  # MYOHW_EMG_DEFAULT_STREAMING_RATE, all four characteristics together
SAMPLE_PERIOD_NS = 1_000_000_000 // EMG_RATE_HZ

# The connection the BLED112-based open-source clients ask for (6 × 1.25 ms interval, no
# slave latency, 64 × 10 ms supervision timeout): 100 notifications a second need a short
# interval. myohw.h itself states none, and bleak offers no way to request them
# (docs/myo.md says what each OS does instead).
CONNECTION_INTERVAL_MS = 7.5
CONNECTION_SLAVE_LATENCY = 0
SUPERVISION_TIMEOUT_MS = 640

# --- commands (myohw_command_t: command byte, payload size, payload) -----------------------


class Command(IntEnum):
    SET_MODE = 0x01
    VIBRATE = 0x03
    DEEP_SLEEP = 0x04
    SET_SLEEP_MODE = 0x09
    UNLOCK = 0x0A


class EmgMode(IntEnum):
    NONE = 0x00
    FILTERED = 0x02  # myohw_emg_mode_send_emg
    RAW = 0x03  # myohw_emg_mode_send_emg_raw: unfiltered, what the paper records


class ImuMode(IntEnum):
    NONE = 0x00
    DATA = 0x01
    EVENTS = 0x02
    ALL = 0x03
    RAW = 0x04


class ClassifierMode(IntEnum):
    DISABLED = 0x00
    ENABLED = 0x01


class SleepMode(IntEnum):
    NORMAL = 0x00  # sleeps after a while without motion
    NEVER_SLEEP = 0x01


class Vibration(IntEnum):
    NONE = 0x00
    SHORT = 0x01
    MEDIUM = 0x02
    LONG = 0x03


def _command(command: Command, *payload: int) -> bytes:
    return bytes([command, len(payload), *payload])


def set_mode_command(
    emg: EmgMode, imu: ImuMode = ImuMode.NONE, classifier: ClassifierMode = ClassifierMode.DISABLED
) -> bytes:
    return _command(Command.SET_MODE, emg, imu, classifier)


def set_sleep_mode_command(mode: SleepMode) -> bytes:
    return _command(Command.SET_SLEEP_MODE, mode)


def vibrate_command(vibration: Vibration) -> bytes:
    return _command(Command.VIBRATE, vibration)


# EMG streams whether the armband is locked or not (locking only gates the on-board pose
# classifier, which stays disabled), so no unlock command is needed.
START_RAW_EMG = set_mode_command(EmgMode.RAW)
STOP_STREAMING = set_mode_command(EmgMode.NONE)
NEVER_SLEEP = set_sleep_mode_command(SleepMode.NEVER_SLEEP)
NORMAL_SLEEP = set_sleep_mode_command(SleepMode.NORMAL)

# --- errors ------------------------------------------------------------------------------


class MyoError(OrthosisError):
    """Root of the Myo source's errors."""


class MyoProtocolError(MyoError, ValueError):
    """Bytes from the armband that do not fit the protocol; ``reason`` names the rule broken."""

    def __init__(self, reason: str, text: str) -> None:
        super().__init__(f"{reason}: {text}")
        self.reason = reason
        self.text = text


# --- the firmware version ----------------------------------------------------------------

_HARDWARE_REVISIONS = {0: "unknown", 1: "REV-C (Myo Alpha)", 2: "REV-D"}
PROTOCOL_MAJOR = 1  # MYOHW_FIRMWARE_VERSION_MAJOR: the interface myohw.h describes


@dataclass(frozen=True)
class FirmwareVersion:
    major: int
    minor: int
    patch: int
    hardware_revision: int

    def __str__(self) -> str:
        hardware = _HARDWARE_REVISIONS.get(self.hardware_revision, str(self.hardware_revision))
        return f"{self.major}.{self.minor}.{self.patch} (hardware {hardware})"


def decode_firmware_version(data: bytes) -> FirmwareVersion:
    """myohw_fw_version_t: four uint16. myohw.h calls its values big-endian, but BLE
    attributes are little-endian and so is what the open-source clients decode (firmware
    1.5.1970 reads as such only that way); not checked on an armband here."""
    if len(data) != 8:
        raise MyoProtocolError(
            "wrong_length", f"firmware version of {len(data)} bytes: expected 8 (four uint16)"
        )
    return FirmwareVersion(*struct.unpack("<4H", data))


# --- EMG notifications into readings -------------------------------------------------------


@dataclass(frozen=True)
class DecodedNotification:
    """What one notification gave: its two samples, and what the decoder had to assume."""

    readings: tuple[EmgReading, EmgReading]
    lost_samples: int  # skipped in the characteristics' rotation, before these two
    skipped_samples: int  # the counter fell behind host time and was moved on (clock rule)


class EmgDecoder:
    """Raw EMG notifications → ``EmgReading``s (kind ``raw``) on a 5 ms sample grid.

    The Myo sends no timestamps. Sensor time is a sample counter: sample *k* is at
    *k* × 5 ms, the first sample of the first notification at 0 (the notification's receive
    time then defines sensor time 0 + 5 ms on the host's clock).

    - **Rotation.** The four characteristics notify in turn (0, 1, 2, 3, 0, …). A skipped
      index means lost notifications: two samples each, counted in ``total_lost_samples``,
      and the counter moves on over them. A loss of whole rotations (4, 8, … notifications)
      cannot be seen this way; the clock rule below catches it.
    - **Clock.** *Lateness* is how much later a notification arrives (host time since sensor
      time 0) than its last sample's counter time; its running minimum is the link's
      latency floor, and *lag* is lateness above that floor. When every notification for
      ``lag_window_ns`` of host time has lagged by more than ``max_lag_ns``, the counter
      is behind the armband (an unseen loss, or an armband slower than 200 Hz): it moves
      on by the smallest lag of that run, in whole samples, counted in
      ``total_skipped_samples``. A short host stall (notifications late, then in a burst)
      never lags for the whole window, so it moves nothing. The counter never goes back:
      an armband faster than 200 Hz only lowers the floor.
    - **Reconnection.** After ``resume()`` the next notification starts a new rotation at
      the host time elapsed since sensor time 0 (but never before the last sample + 5 ms),
      so the gap of a disconnection is kept and sensor time stays increasing.

    Bad notifications raise ``MyoProtocolError`` (``wrong_length``,
    ``unknown_characteristic``) and change nothing.
    """

    def __init__(self, *, max_lag_ns: int = 30_000_000, lag_window_ns: int = 1_000_000_000) -> None:
        # 30 ms: under one lost rotation (8 samples, 40 ms), well over a 7.5 ms link's jitter.
        self.max_lag_ns = max_lag_ns
        self.lag_window_ns = lag_window_ns
        self.total_lost_samples = 0
        self.total_skipped_samples = 0
        self._origin_host_ns: int | None = None  # host time of sensor time 0
        self._expected_index: int | None = None  # None: (re)start of a rotation
        self._next_sample = 0
        self._floor_ns = 0
        self._lagging_since_ns: int | None = None
        self._smallest_lag_ns = 0

    def resume(self) -> None:
        """The link was re-established: the next notification starts a new rotation."""
        self._expected_index = None
        self._lagging_since_ns = None

    def decode(self, index: int, data: bytes, received_ns: int) -> DecodedNotification:
        """One notification of EmgData``index`` (0…3), received at host ``received_ns``."""
        if not 0 <= index < len(EMG_DATA_UUIDS):
            raise MyoProtocolError(
                "unknown_characteristic",
                f"EMG notification on characteristic index {index}: EmgData0..3 are 0..3",
            )
        if len(data) != NOTIFICATION_BYTES:
            raise MyoProtocolError(
                "wrong_length",
                f"EmgData{index} notification of {len(data)} bytes: expected "
                f"{NOTIFICATION_BYTES} (two samples of {EMG_CHANNELS} int8)",
            )
        values = struct.unpack(f"{NOTIFICATION_BYTES}b", data)
        lost = 0
        expected = self._expected_index
        if self._origin_host_ns is None:
            self._origin_host_ns = received_ns - SAMPLE_PERIOD_NS
            first = 0
        elif expected is None:
            elapsed = (received_ns - self._origin_host_ns) // SAMPLE_PERIOD_NS
            first = max(self._next_sample, elapsed - 1)
        else:
            lost = SAMPLES_PER_NOTIFICATION * ((index - expected) % len(EMG_DATA_UUIDS))
            first = self._next_sample + lost
        lateness_ns = received_ns - self._origin_host_ns - (first + 1) * SAMPLE_PERIOD_NS
        if expected is None:  # a new rotation: its latency is the floor
            self._floor_ns = lateness_ns
        skipped = self._skip_for_lag(lateness_ns, received_ns)
        first += skipped
        self._next_sample = first + SAMPLES_PER_NOTIFICATION
        self._expected_index = (index + 1) % len(EMG_DATA_UUIDS)
        self.total_lost_samples += lost
        self.total_skipped_samples += skipped
        readings = (
            EmgReading(first * SAMPLE_PERIOD_NS, "raw", tuple(float(v) for v in values[:8])),
            EmgReading((first + 1) * SAMPLE_PERIOD_NS, "raw", tuple(float(v) for v in values[8:])),
        )
        return DecodedNotification(readings, lost, skipped)

    def _skip_for_lag(self, lateness_ns: int, received_ns: int) -> int:
        """Samples the counter must move on by (the clock rule of the class docstring)."""
        self._floor_ns = min(self._floor_ns, lateness_ns)
        lag_ns = lateness_ns - self._floor_ns
        if lag_ns <= self.max_lag_ns:
            self._lagging_since_ns = None
            return 0
        if self._lagging_since_ns is None:
            self._lagging_since_ns, self._smallest_lag_ns = received_ns, lag_ns
            return 0
        self._smallest_lag_ns = min(self._smallest_lag_ns, lag_ns)
        if received_ns - self._lagging_since_ns < self.lag_window_ns:
            return 0
        self._lagging_since_ns = None
        return self._smallest_lag_ns // SAMPLE_PERIOD_NS
