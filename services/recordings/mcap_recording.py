"""An MCAP recording's sensor and label topics as the evaluator's ``Recording``: the recorded
samples go through the same streaming feature stage as in the live standardiser, so an
offline evaluation of a recording sees exactly the ticks the pipeline saw.

A source is ``FILE.mcap`` or ``FILE.mcap#device=ID`` (needed when the file holds several
devices); anything else is handed to ``orthosis.studies.evaluation.load_recording``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from orthosis.errors import InvalidInputError
from orthosis.features.feature_assembler import FeatureAssembler
from orthosis.features.feature_stage import FeatureSpec
from orthosis.recording import Recording
from orthosis.wire.messages import (
    EmgSample,
    JointAngleSample,
    LabelSample,
    MotorPositionSample,
    PressureSample,
    SensorMessage,
)
from orthosis_services.recordings.errors import RecordingsError
from orthosis_services.recordings.mcap_reader import McapContents, RecordedMessage, read_mcap

#: What a replay publishes and the feature stage reads: the sensors, and the ground truth.
REPLAYED_TOPICS = ("sensors/motor", "sensors/imu", "sensors/pressure", "label", "sensors/emg")
_EMG_LAST = {topic: index for index, topic in enumerate(REPLAYED_TOPICS)}


@dataclass(frozen=True)
class SensorTrack:
    """One device's replayable messages in sensor-time order (at equal times non-EMG before
    EMG, the order the feature stage's tick rule assumes), decoded."""

    device: str
    messages: tuple[SensorMessage, ...]

    def count(self, schema: type[SensorMessage]) -> int:
        return sum(isinstance(m, schema) for m in self.messages)


def choose_device(contents: McapContents, device: str | None) -> str:
    devices = sorted({m.device for m in contents.messages if m.topic in REPLAYED_TOPICS})
    if not devices:
        raise RecordingsError(f"{contents.path} holds no sensor or label messages to replay")
    if device is None:
        if len(devices) > 1:
            raise RecordingsError(
                f"{contents.path} holds devices {devices}: choose one (#device=ID or --device)"
            )
        return devices[0]
    if device not in devices:
        raise RecordingsError(f"{contents.path} has no device {device!r} (it has {devices})")
    return device


def sensor_track(contents: McapContents, device: str) -> SensorTrack:
    """The device's sensor and label messages, validated, in sensor-time order."""
    chosen: list[tuple[int, int, int, int, RecordedMessage]] = []
    for index, message in enumerate(contents.messages):
        if message.device == device and message.topic in REPLAYED_TOPICS:
            # Samples of one topic at the same sensor time go in publication (sequence)
            # order, as the live stage saw them, whatever order the recorder received them.
            key = (message.publish_time_ns, _EMG_LAST[message.topic], message.sequence, index)
            chosen.append((*key, message))
    chosen.sort(key=lambda item: item[:4])
    decoded: list[SensorMessage] = []
    for *_, message in chosen:
        try:
            value = message.decoded()
        except InvalidInputError as error:
            raise RecordingsError(f"{contents.path}: a {message.key} message: {error}") from None
        assert isinstance(value, SensorMessage)  # every replayed topic carries one
        decoded.append(value)
    return SensorTrack(device, tuple(decoded))


def push_held_sample(assembler: FeatureAssembler, message: SensorMessage) -> None:
    """Hand a motor, joint-angle or pressure sample to ``assembler``; other messages (EMG,
    labels) need more than a push and are left to the caller."""
    if isinstance(message, MotorPositionSample):
        assembler.push_motor(message.sensor_time_ns, message.motor_position_counts)
    elif isinstance(message, JointAngleSample):
        assembler.push_joint_angle(message.sensor_time_ns, message.joint_angle_rad)
    elif isinstance(message, PressureSample):
        assembler.push_pressure(message.sensor_time_ns, message.pressure_n)


def track_recording(track: SensorTrack, name: str) -> Recording:
    """The 100 Hz feature ticks (unstandardised) and their labels, as the live feature stage
    with every present modality computes them. Each tick's label is the one in force at its
    time (ticks before the first label take the first one); no labels: unlabelled."""
    emg = [m for m in track.messages if isinstance(m, EmgSample)]
    if not emg:
        raise RecordingsError(f"recording {name!r}: device {track.device!r} has no EMG")
    spec = FeatureSpec(
        emg_kind=emg[0].kind,
        motor=track.count(MotorPositionSample) > 0,
        joint_angle=track.count(JointAngleSample) > 0,
        pressure=track.count(PressureSample) > 0,
    )
    assembler = FeatureAssembler(spec)
    tick_times: list[int] = []
    rows: list[NDArray[np.float64]] = []
    label_times: list[int] = []
    label_values: list[int] = []
    try:
        for message in track.messages:
            if isinstance(message, EmgSample):
                for tick in assembler.push_emg(message.sensor_time_ns, message.emg):
                    tick_times.append(tick.tick_time_ns)
                    rows.append(tick.features)
            elif isinstance(message, LabelSample):
                label_times.append(message.sensor_time_ns)
                label_values.append(int(message.intent))
            else:
                push_held_sample(assembler, message)
    except InvalidInputError as error:
        raise RecordingsError(f"recording {name!r}: {error}") from None
    if not rows:
        raise RecordingsError(f"recording {name!r}: its samples complete no 100 Hz tick")
    times = np.array(tick_times, dtype=np.int64)
    labels = None
    if label_values:
        at = np.searchsorted(np.array(label_times, dtype=np.int64), times, side="right") - 1
        labels = np.array(label_values, dtype=np.int8)[np.maximum(at, 0)]
    return Recording(
        name=name,
        tick_time_ns=times,
        features=np.vstack(rows),
        feature_names=spec.feature_names,
        labels=labels,
    )


def load_mcap_recording(source: str | os.PathLike[str]) -> Recording:
    """``FILE.mcap[#device=ID]`` → its ``Recording`` named ``<file stem>/<device>``."""
    path, device = parse_mcap_source(os.fspath(source))
    contents = read_mcap(path)
    chosen = choose_device(contents, device)
    return track_recording(sensor_track(contents, chosen), f"{path.stem}/{chosen}")


def parse_mcap_source(text: str) -> tuple[Path, str | None]:
    path_text, hash_sign, selector = text.partition("#")
    if not hash_sign:
        return Path(text), None
    key, equals, value = selector.partition("=")
    if key != "device" or not equals or not value:
        raise InvalidInputError(f"{text}: an MCAP source takes only #device=ID, got #{selector}")
    return Path(path_text), value


def is_mcap_source(source: str | os.PathLike[str]) -> bool:
    return os.fspath(source).partition("#")[0].lower().endswith(".mcap")


def load_any_recording(source: str | os.PathLike[str]) -> Recording:
    """What ``orthosis evaluate`` and ``train`` read: an MCAP recording, or any source
    ``orthosis.studies.evaluation.load_recording`` knows (lab CSV, data-set folders, selectors)."""
    if is_mcap_source(source):
        return load_mcap_recording(source)
    # Imported here: the evaluator pulls in scipy.stats (~5 s of start-up without bytecode
    # caches), which the replay, a user of this module, never needs.
    from orthosis.studies.evaluation import load_recording  # noqa: PLC0415

    return load_recording(os.fspath(source))
