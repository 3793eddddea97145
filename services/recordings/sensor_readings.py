"""A gateway reading and the sensor or label message it is published as, both ways: the
import writes readings as messages, a replay turns recorded messages back into readings."""

from __future__ import annotations

from orthosis.wire import keys
from orthosis.wire.keys import Modality
from orthosis.wire.messages import (
    EmgSample,
    JointAngleSample,
    LabelSample,
    MotorPositionSample,
    PressureSample,
    SensorMessage,
)
from orthosis_services.gateway.sources import EmgReading, LabelReading, Reading, ScalarReading


def reading_message(device: str, seq: int, reading: Reading) -> tuple[str, SensorMessage]:
    """A reading as the gateway publishes it: its key and message."""
    common = {"device": device, "seq": seq, "sensor_time_ns": reading.sensor_time_ns}
    if isinstance(reading, EmgReading):
        emg = EmgSample(**common, kind=reading.kind, emg=list(reading.emg))
        return keys.sensor(device, Modality.EMG), emg
    if isinstance(reading, LabelReading):
        return keys.label(device), LabelSample(**common, intent=reading.intent)
    key = keys.sensor(device, reading.modality)
    if reading.modality == Modality.MOTOR:
        return key, MotorPositionSample(**common, motor_position_counts=reading.value)
    if reading.modality == Modality.IMU:
        return key, JointAngleSample(**common, joint_angle_rad=reading.value)
    return key, PressureSample(**common, pressure_n=reading.value)


def reading_of(message: SensorMessage) -> Reading:
    """The gateway reading a recorded sensor or label message came from."""
    time_ns = message.sensor_time_ns
    if isinstance(message, EmgSample):
        return EmgReading(time_ns, message.kind, tuple(message.emg))
    if isinstance(message, LabelSample):
        return LabelReading(time_ns, message.intent)
    if isinstance(message, MotorPositionSample):
        return ScalarReading(time_ns, Modality.MOTOR, message.motor_position_counts)
    if isinstance(message, JointAngleSample):
        return ScalarReading(time_ns, Modality.IMU, message.joint_angle_rad)
    assert isinstance(message, PressureSample)
    return ScalarReading(time_ns, Modality.PRESSURE, message.pressure_n)
