"""What ``orthosis recording info`` shows about a recording: per topic the message count,
rate and time span, the model versions seen, the metadata, and — when the recording holds
both labels and classifier motor commands — the motor-command accuracy of the session."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from orthosis.studies.metrics import motor_command_accuracy
from orthosis.wire.messages import (
    IntentMessage,
    LabelSample,
    Message,
    ModelAnnouncement,
    MotorCommandMessage,
    SensorMessage,
)
from orthosis_services.recordings.mcap_reader import McapContents


@dataclass(frozen=True)
class TopicSummary:
    """Times are sensor times (``publish_time``) where the topic's messages carry one, else
    receive times (``log_time``): ``sensor_time`` says which."""

    key: str
    schema: str
    messages: int
    first_time_ns: int
    last_time_ns: int
    sensor_time: bool = True

    @property
    def duration_s(self) -> float:
        return (self.last_time_ns - self.first_time_ns) / 1e9

    @property
    def rate_hz(self) -> float:
        span = self.duration_s
        return (self.messages - 1) / span if span > 0 else 0.0


@dataclass(frozen=True)
class DeviceAccuracy:
    device: str
    ticks: int
    motor_command_accuracy: float


@dataclass(frozen=True)
class RecordingInfo:
    path: str
    size_bytes: int
    complete: bool
    library: str
    topics: tuple[TopicSummary, ...]
    model_versions: dict[str, list[int]]
    metadata: dict[str, dict[str, str]]
    accuracy: tuple[DeviceAccuracy, ...] = field(default=())

    @property
    def duration_s(self) -> float:
        """Sensor time from the first to the last message of the sensor-timed topics."""
        timed = [t for t in self.topics if t.sensor_time]
        if not timed:
            return 0.0
        first = min(t.first_time_ns for t in timed)
        return (max(t.last_time_ns for t in timed) - first) / 1e9


def summarise(contents: McapContents) -> RecordingInfo:
    times: dict[str, list[int]] = {}
    schemas: dict[str, type[Message]] = {}
    for message in contents.messages:
        timed = _sensor_timed(message.schema)
        times.setdefault(message.key, []).append(
            message.publish_time_ns if timed else message.log_time_ns
        )
        schemas[message.key] = message.schema
    topics = tuple(
        TopicSummary(
            key,
            schemas[key].__name__,
            len(values),
            min(values),
            max(values),
            sensor_time=_sensor_timed(schemas[key]),
        )
        for key, values in sorted(times.items())
    )
    header = contents.header
    return RecordingInfo(
        path=str(contents.path),
        size_bytes=contents.size_bytes,
        complete=contents.complete,
        library=header.library if header is not None else "",
        topics=topics,
        model_versions=_model_versions(contents),
        metadata={record.name: dict(record.metadata) for record in contents.metadata},
        accuracy=tuple(_accuracies(contents)),
    )


def _sensor_timed(schema: type[Message]) -> bool:
    """Messages whose ``publish_time`` the recorder set to their sensor time, always."""
    return issubclass(schema, SensorMessage | ModelAnnouncement)


def _model_versions(contents: McapContents) -> dict[str, list[int]]:
    versions: dict[str, set[int]] = {}
    for message in contents.messages:
        if message.topic in ("intent", "model"):
            decoded = message.decoded()
            assert isinstance(decoded, IntentMessage | ModelAnnouncement)
            versions.setdefault(message.device, set()).add(decoded.model_version)
    return {device: sorted(found) for device, found in sorted(versions.items())}


def _accuracies(contents: McapContents) -> Iterator[DeviceAccuracy]:
    for device in contents.devices:
        labels: list[LabelSample] = []
        commands: dict[int, MotorCommandMessage] = {}
        for message in contents.messages:
            if message.device != device:
                continue
            if message.topic == "label":
                label = message.decoded()
                assert isinstance(label, LabelSample)
                labels.append(label)
            elif message.topic == "motor/command":
                command = message.decoded()
                assert isinstance(command, MotorCommandMessage)
                if command.source == "classifier":
                    commands.setdefault(command.seq, command)
        if not labels or not commands:
            continue
        labels.sort(key=lambda m: m.sensor_time_ns)
        label_times = np.array([m.sensor_time_ns for m in labels], dtype=np.int64)
        ticks = sorted(commands)
        command_times = np.array([commands[t].sensor_time_ns for t in ticks], dtype=np.int64)
        at = np.maximum(np.searchsorted(label_times, command_times, side="right") - 1, 0)
        truth = np.array([int(labels[i].intent) for i in at], dtype=np.int8)
        predicted = np.array([int(commands[t].command) for t in ticks], dtype=np.int8)
        yield DeviceAccuracy(device, len(ticks), motor_command_accuracy(predicted, truth))


def format_info(info: RecordingInfo) -> str:
    state = "finished" if info.complete else "NOT finished (repair it)"
    lines = [
        f"{info.path}: {info.size_bytes / 1e6:.2f} MB, {state}, written by {info.library}",
        f"duration {info.duration_s:.2f} s (sensor time), {len(info.topics)} topics",
        "",
        f"{'topic':<34} {'schema':<20} {'messages':>9} {'rate/Hz':>8} {'span/s':>8}",
    ]
    lines.extend(
        f"{t.key:<34} {t.schema:<20} {t.messages:>9} {t.rate_hz:>8.1f} {t.duration_s:>8.2f}"
        + ("" if t.sensor_time else "  (receive time)")
        for t in info.topics
    )
    if info.model_versions:
        lines.append("")
        for device, versions in info.model_versions.items():
            shown = ", ".join(str(v) for v in versions)
            lines.append(f"model versions of {device}: {shown}")
    for accuracy in info.accuracy:
        lines.append(
            f"motor-command accuracy of {accuracy.device}: "
            f"{accuracy.motor_command_accuracy:.4f} over {accuracy.ticks} ticks"
        )
    for name, data in info.metadata.items():
        lines.append("")
        lines.append(f"metadata {name}:")
        lines.extend(f"  {key} = {value}" for key, value in sorted(data.items()))
    return "\n".join(lines)
