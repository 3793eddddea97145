"""What the emulated firmware sends up, frame by frame, as ``orthosis_services.serial_link``
defines it: one tick's sensor frames in the order the gateway expects (the non-EMG frames of
a time before its EMG frame), the button and the status at their own rates, the boot frame.
Pure: the tick's streams in, bytes out."""

from __future__ import annotations

import math

import numpy as np

from orthosis.sim.simulated_session import SimulatedStreams
from orthosis_services.device_emulator.firmware import FirmwareStatus
from orthosis_services.serial_link.frames import PROTOCOL_VERSION, FrameType, encode_frame

FIRMWARE_ID = "orthosis-emulator-2.0"
STATUS_PERIOD_US = 100_000
BUTTON_REPEAT_US = 100_000
# The back of the hand sways slowly (breathing, posture) around this pitch: the joint angle
# is the difference of the two IMUs, so the hand's own motion must cancel out.
HAND_PITCH_RAD = 0.3
HAND_SWAY_RAD = 0.05
HAND_SWAY_PERIOD_S = 7.0


def hand_pitch_rad(time_us: int) -> float:
    return HAND_PITCH_RAD + HAND_SWAY_RAD * math.sin(
        2 * math.pi * time_us / 1e6 / HAND_SWAY_PERIOD_S
    )


def _decimal(value: float, digits: int) -> str:
    """A field in the protocol's strict decimal syntax (no exponent)."""
    return f"{value:.{digits}f}"


class Uplink:
    """The frame numbering of one boot; ``boot`` starts a new one."""

    def __init__(self) -> None:
        self._seq: dict[str, int] = {}
        self._last_button_us: int | None = None
        self._last_button: bool | None = None
        self._last_status_us: int | None = None
        self._last_status: FirmwareStatus | None = None

    def _frame(
        self, frame_type: FrameType, time_us: int, fields: tuple[float | int | str, ...]
    ) -> bytes:
        seq = self._seq.get(frame_type, 0)
        self._seq[frame_type] = seq + 1
        return encode_frame(frame_type, seq % 2**32, time_us, fields)

    def boot(self, time_us: int) -> bytes:
        self._seq.clear()
        self._last_button_us = self._last_button = self._last_status_us = None
        self._last_status = None
        return self._frame("B", time_us, (FIRMWARE_ID, PROTOCOL_VERSION))

    def tick(
        self,
        streams: SimulatedStreams,
        *,
        button_pressed: bool,
        status: FirmwareStatus,
    ) -> bytes:
        """The frames of one block (one tick, usually), oldest first."""
        out: list[bytes] = []
        emg_kind: FrameType = "E" if streams.emg_kind == "envelope" else "R"
        emg_times = np.asarray(streams.emg.times_ns).tolist()
        emg_values = np.asarray(streams.emg.values).tolist()
        motors = np.asarray(streams.motor.values).tolist()
        joints = np.asarray(streams.joint_angle.values).tolist()
        pressures = np.asarray(streams.pressure.values).tolist()
        emg_index = 0
        for index, time_ns in enumerate(np.asarray(streams.motor.times_ns).tolist()):
            time_us = time_ns // 1_000
            # Raw EMG at 200 Hz has a sample between ticks: send it in time order.
            while emg_index < len(emg_times) and emg_times[emg_index] < time_ns:
                out.append(self._emg(emg_kind, emg_times[emg_index], emg_values[emg_index]))
                emg_index += 1
            hand = hand_pitch_rad(time_us)
            finger = joints[index] + hand
            out.append(self._frame("M", time_us, (_decimal(motors[index], 0),)))
            out.append(self._frame("I", time_us, (_decimal(finger, 5), _decimal(hand, 5))))
            out.append(self._frame("P", time_us, (_decimal(pressures[index], 4),)))
            out.extend(self._button(time_us, button_pressed))
            out.extend(self._status(time_us, status))
            while emg_index < len(emg_times) and emg_times[emg_index] == time_ns:
                out.append(self._emg(emg_kind, emg_times[emg_index], emg_values[emg_index]))
                emg_index += 1
        for time_ns, values in zip(emg_times[emg_index:], emg_values[emg_index:], strict=True):
            out.append(self._emg(emg_kind, time_ns, values))
        return b"".join(out)

    def _emg(self, frame_type: FrameType, time_ns: int, values: list[float]) -> bytes:
        return self._frame(frame_type, time_ns // 1_000, tuple(str(round(v)) for v in values))

    def _button(self, time_us: int, pressed: bool) -> list[bytes]:
        last = self._last_button_us
        if pressed == self._last_button and last is not None and time_us - last < BUTTON_REPEAT_US:
            return []
        self._last_button, self._last_button_us = pressed, time_us
        return [self._frame("K", time_us, (int(pressed),))]

    def _status(self, time_us: int, status: FirmwareStatus) -> list[bytes]:
        last = self._last_status_us  # at its rate, and at once when it changes
        if status == self._last_status and last is not None and time_us - last < STATUS_PERIOD_US:
            return []
        self._last_status, self._last_status_us = status, time_us
        return [self._frame("S", time_us, (status.mode, int(status.host_link), status.rx_errors))]
