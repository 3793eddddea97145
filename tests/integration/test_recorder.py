"""The recorder as a real process over a real Zenoh router: what a plain session publishes on
several topics of two devices ends up in a finished MCAP file, channel by channel and in
order, with a valid JSON schema per message type; bad input is counted, not written."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from mcap.reader import make_reader
from mcap.records import Metadata
from mcap.summary import Summary

from orthosis.intents import Intent, MotorCommand
from orthosis.wire import keys
from orthosis.wire.messages import Event, Message, decode, encode
from orthosis.wire.tick_batches import BatchItem, encode_batch
from orthosis.wire.topic_schemas import JSON_SCHEMA_DIALECT, TOPIC_SCHEMAS
from orthosis_services.bus import topic_of
from tests.integration.conftest import Collect, Collector, StartService, put_message
from tests.mcap_doctor import assert_doctor_passes

MS = 1_000_000
CHUNK_SIZE_BYTES = 16 * 1024  # small, so that even this short recording spans several chunks


Fields = Callable[[int, int], dict[str, Any]]


def stream(key: str, n: int, period_ms: int, fields: Fields) -> tuple[str, list[Message]]:
    """``n`` messages on ``key`` of the schema the core maps its topic to: a topic the map
    lacks, or fields that are not its schema's, fail here rather than go unrecorded."""
    schema = TOPIC_SCHEMAS[topic_of(key)]
    return key, [schema.model_validate(fields(seq, seq * period_ms * MS)) for seq in range(n)]


def session_of(device: str) -> dict[str, list[Message]]:
    """A few hundred messages of every topic of one device, keyed by concrete key."""
    d = device
    ticks = [
        stream(keys.features(d), 100, 10, lambda s, t: {
            "device": d, "seq": s, "sensor_time_ns": t, "feature_names": ["e1", "motor"],
            "features": [0.1 * s, -1.0], "model_version": 0,
        }),
        stream(keys.learners(d), 50, 10, lambda s, t: {
            "device": d, "seq": s, "sensor_time_ns": t, "model_version": 0, "config_version": 0,
            "features": [0.5, 1.5], "filtered_probabilities": [[0.2, 0.5, 0.3]],
            "entropies": [0.9],
        }),
        stream(keys.intent(d), 100, 10, lambda s, t: {
            "device": d, "seq": s, "sensor_time_ns": t, "intent": Intent(s % 3),
            "ensemble_probabilities": [0.2, 0.5, 0.3], "model_version": 0, "config_version": 0,
        }),
        stream(keys.oracle_status(d), 20, 10, lambda s, t: {
            "device": d, "seq": s, "sensor_time_ns": t, "model_version": 0, "pooled_samples": s,
            "oracle_updates": 0,
        }),
        stream(keys.motor_command(d), 20, 10, lambda s, t: {
            "device": d, "seq": s, "sensor_time_ns": t, "command": MotorCommand(s % 2),
            "source": "classifier", "model_version": 0,
        }),
        stream(keys.motor_state(d), 20, 10, lambda s, t: {
            "device": d, "seq": s, "sensor_time_ns": t, "position_counts": 10.0 * s,
            "velocity_counts_per_s": 100.0, "command": MotorCommand.RETRACT_TENDON,
            "holding": False, "override_pressed": False, "wall_time_ns": time.time_ns(),
        }),
    ]  # fmt: skip
    sensors = [
        stream(keys.sensor(d, keys.Modality.EMG), 100, 5, lambda s, t: {
            "device": d, "seq": s, "sensor_time_ns": t, "kind": "raw",
            "emg": [float(s % 7 - 3)] * 8,
        }),
        stream(keys.sensor(d, keys.Modality.IMU), 50, 10, lambda s, t: {
            "device": d, "seq": s, "sensor_time_ns": t, "joint_angle_rad": 0.01 * s,
        }),
        stream(keys.sensor(d, keys.Modality.PRESSURE), 50, 10, lambda s, t: {
            "device": d, "seq": s, "sensor_time_ns": t, "pressure_n": 0.5,
        }),
        stream(keys.sensor(d, keys.Modality.MOTOR), 50, 10, lambda s, t: {
            "device": d, "seq": s, "sensor_time_ns": t, "motor_position_counts": 2.0 * s,
        }),
        stream(keys.label(d), 20, 10, lambda s, t: {
            "device": d, "seq": s, "sensor_time_ns": t, "intent": Intent.OPEN,
        }),
    ]  # fmt: skip
    rare = [
        stream(keys.model(d), 1, 0, lambda s, t: {
            "device": d, "model_version": 1, "oracle_updates": 1, "sensor_time_ns": 500 * MS,
            "tick": 50, "model": {"format": "orthosis-model", "learners": []},
        }),
        stream(keys.config(d), 1, 0, lambda s, t: {"device": d, "config_version": 1}),
        stream(keys.override(d), 2, 0, lambda s, t: {
            "device": d, "seq": s, "pressed": s == 0, "wall_time_ns": time.time_ns(),
        }),
        stream(keys.therapist_override(d), 2, 0, lambda s, t: {
            "device": d, "seq": s + 1, "pressed": s == 0, "wall_time_ns": time.time_ns(),
        }),
        stream(keys.cue(d), 1, 0, lambda s, t: {
            "device": d, "calibration_id": "c1", "seq": 0, "protocol": "practice", "step": 0,
            "steps": 1, "condition": 3, "text": "Open your hand", "instruction": Intent.OPEN,
            "label": Intent.OPEN, "duration_ns": 3_000 * MS, "sensor_time_ns": 100 * MS,
            "wall_time_ns": time.time_ns(),
        }),
        stream(keys.calibration_motor(d), 1, 0, lambda s, t: {
            "device": d, "calibration_id": "c1", "seq": 0, "active": True,
            "command": MotorCommand.RETRACT_TENDON, "wall_time_ns": time.time_ns(),
        }),
        stream(keys.events(d), 3, 1, lambda s, t: {
            "device": d, "service": "test", "kind": "note", "severity": "info",
            "text": f"note {s}", "wall_time_ns": time.time_ns(),
            "sensor_time_ns": t if s else None,
        }),
        stream(keys.acknowledgement(d), 2, 0, lambda s, t: {
            "device": d, "service": "inference", "wall_time_ns": time.time_ns(),
            **(
                {"subject": {"kind": "config", "config_version": 1}, "outcome": "applied",
                 "text": "config version 1 in force"}
                if s == 0 else
                {"subject": {"kind": "model", "model_version": 1, "fingerprint": "0" * 64},
                 "outcome": "rejected", "reason": "incompatible_model",
                 "text": "model version 1: its features differ"}
            ),
        }),
    ]  # fmt: skip
    return dict([*sensors, *ticks, *rare])


def interleaved(published: dict[str, list[Message]]) -> Iterator[tuple[str, Message]]:
    """The messages in a live-like order: round robin over the keys."""
    queues = {key: list(messages) for key, messages in published.items()}
    while queues:
        for key in list(queues):
            yield key, queues[key].pop(0)
            if not queues[key]:
                del queues[key]


def put(session: zenoh.Session, key: str, payload: bytes) -> None:
    # BLOCK and one priority: nothing is lost and order is kept, so counts must match exactly.
    put_message(session, key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def read_recording(path: Path) -> tuple[Summary, list[tuple[str, Any]], dict[str, Metadata]]:
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None, f"{path} has no summary: it was not finished"
        messages = [(channel.topic, message) for _, channel, message in reader.iter_messages()]
        metadata = {record.name: record for record in reader.iter_metadata()}
    return summary, messages, metadata


def check_json_schema(name: str, data: bytes, schema: type[Message]) -> None:
    """A JSON schema of the draft pydantic writes, whose every ``$ref`` resolves and whose
    properties are exactly the message's fields."""
    document = json.loads(data)
    assert document["$schema"] == JSON_SCHEMA_DIALECT, name
    assert document["type"] == "object", name
    assert document["title"] == schema.__name__, name
    assert set(document["properties"]) == set(schema.model_fields), name
    assert set(document["required"]) <= set(document["properties"]), name
    definitions = document.get("$defs", {})

    def refs(node: Any) -> Iterator[str]:
        if isinstance(node, dict):
            if "$ref" in node:
                yield node["$ref"]
            for value in node.values():
                yield from refs(value)
        elif isinstance(node, list):
            for value in node:
                yield from refs(value)

    for ref in refs(document):
        assert ref.startswith("#/$defs/"), ref
        assert ref.removeprefix("#/$defs/") in definitions, ref


def wait_for_rejection(events: Collector[Event], device: str, topic: str, reason: str) -> None:
    events.expect(
        lambda e: (
            e.service == "recorder"
            and e.kind == "rejected"
            and e.details.get("topic") == topic
            and e.details.get("reason") == reason
        ),
        what=f"the recorder's {reason} rejection on {device}/{topic}",
    )


def test_a_session_of_two_devices_is_recorded_channel_by_channel(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    devices = ["d1", "d2"]
    events = {device: collect(keys.events(device), Event) for device in devices}
    recorder = start_service(
        "recorder", "recorder", devices, "--device", "d1", "--device", "d2",
        "--directory", str(tmp_path / "recordings"), "--chunk-size-bytes", str(CHUNK_SIZE_BYTES),
    )  # fmt: skip
    published = {key: msgs for d in devices for key, msgs in session_of(d).items()}
    before_ns = time.time_ns()
    for key, message in interleaved(published):
        put(session, key, encode(message))
    # Bad input, then a marker per device: once the recorder reports the marker, it has
    # handled everything that device's subscriber received before (one link, one priority).
    emg_d1 = encode(published[keys.sensor("d1", keys.Modality.EMG)][0])
    bad = [
        (keys.sensor("d1", keys.Modality.EMG), b"{not json"),
        (keys.sensor("d1", keys.Modality.EMG), emg_d1.replace(b'"kind":"raw"', b'"kind":"x"')),
        (keys.intent("d1"), encode(published[keys.features("d1")][0])),  # wrong schema
        (keys.features("d2"), encode(published[keys.features("d1")][1])),  # foreign device
    ]
    for key, payload in bad:
        put(session, key, payload)
    for device in devices:
        # Inside a batch, as every stream is recorded: the recorder names the unknown topic.
        marker = encode_batch([BatchItem(device, "no/such/topic", b"{}")])
        put(session, keys.batch("sensors", "test"), marker)
    for device in devices:
        wait_for_rejection(events[device], device, "no/such/topic", "unknown_topic")
    after_ns = time.time_ns()
    assert recorder.stop() == 0, recorder.log()

    files = sorted((tmp_path / "recordings").glob("*.mcap"))
    assert [f.name.split("_")[0] for f in files] == ["d1+d2"]
    summary, messages, metadata = read_recording(files[0])
    assert_doctor_passes(files[0])

    # Exactly what was published, per channel and in order; the recorder's own events besides.
    recorded: dict[str, list[Message]] = {}
    for topic, record in messages:
        schema = TOPIC_SCHEMAS[topic_of(topic)]
        message = decode(schema, record.data)
        assert isinstance(message, schema)
        sensor_time_ns = getattr(message, "sensor_time_ns", None)
        assert record.publish_time == (
            record.log_time if sensor_time_ns is None else sensor_time_ns
        )
        assert record.sequence == getattr(message, "seq", 0)
        if not (isinstance(message, Event) and message.service == "recorder"):
            assert before_ns <= record.log_time <= after_ns  # the time it was received
            recorded.setdefault(topic, []).append(message)
    assert recorded == published
    recorder_events = Counter(
        (decode(Event, record.data).device, decode(Event, record.data).kind)
        for topic, record in messages
        if topic_of(topic) == "events" and decode(Event, record.data).service == "recorder"
    )
    assert recorder_events[("d1", "recording_started")] == 1
    assert recorder_events[("d1", "rejected")] >= 1

    # The summary: one channel per key, one schema per message type, all valid JSON schemas.
    assert summary.statistics is not None
    assert summary.statistics.message_count == len(messages)
    topics = {channel.topic: channel for channel in summary.channels.values()}
    assert set(topics) == set(published)
    assert all(channel.message_encoding == "json" for channel in topics.values())
    # One per message type, shared by the devices and by the topics of one type (override).
    assert len(summary.schemas) == len(set(TOPIC_SCHEMAS.values()))
    for channel in topics.values():
        schema_record = summary.schemas[channel.schema_id]
        expected = TOPIC_SCHEMAS[topic_of(channel.topic)]
        assert schema_record.encoding == "jsonschema"
        assert schema_record.name == f"orthosis.{expected.__name__}.v1"
        check_json_schema(schema_record.name, schema_record.data, expected)

    # Small zstd chunks: a crash loses little.
    assert len(summary.chunk_indexes) > 1
    # A chunk closes once past the size; schema and channel records travel in chunks too.
    largest = max(len(record.data) for _, record in messages) + 64
    registrations = sum(len(schema.data) + 256 for schema in summary.schemas.values())
    registrations += 256 * len(summary.channels)
    for chunk in summary.chunk_indexes:
        assert chunk.compression == "zstd"
        assert chunk.uncompressed_size <= CHUNK_SIZE_BYTES + largest + registrations

    # What was refused is counted in the file, not written.
    assert metadata["recording"].metadata["devices"] == "d1,d2"
    stats = metadata["recorder_stats"].metadata
    assert int(stats["rejected"]) == len(bad) + len(devices)
    assert stats["dropped_queue_full"] == "0"
    assert int(stats["messages_written"]) == len(messages)


def test_sigint_finishes_an_empty_recording(start_service: StartService, tmp_path: Path) -> None:
    output = tmp_path / "empty.mcap"
    recorder = start_service(
        "recorder", "recorder", ["d1"], "--device", "d1", "--output", str(output)
    )
    recorder.process.send_signal(signal.SIGINT)
    assert recorder.stop() == 0, recorder.log()
    summary, messages, metadata = read_recording(output)
    assert_doctor_passes(output)
    # Only its own "recording_started" event, which it hears on the bus like any other.
    assert [topic for topic, _ in messages] in ([], [keys.events("d1")])
    assert summary.statistics is not None
    assert metadata["recorder_stats"].metadata["rejected"] == "0"


def test_an_existing_output_file_is_never_overwritten(router_endpoint: str, tmp_path: Path) -> None:
    output = tmp_path / "taken.mcap"
    output.write_bytes(b"precious")
    result = subprocess.run(
        [sys.executable, "-m", "orthosis_services.recorder", "--connect", router_endpoint,
         "--device", "d1", "--output", str(output)],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert result.returncode == 1
    assert "refusing to overwrite" in result.stderr
    assert output.read_bytes() == b"precious"


@pytest.mark.parametrize(
    ("arguments", "complaint"),
    [
        (["--device", "d1"], "exactly one of output"),
        (["--device", "d/1", "--directory", "x"], "device id"),
        (["--device", "d1", "--output", "a.mcap", "--directory", "x"], "not allowed with"),
    ],
)
def test_bad_arguments_are_refused_with_a_clear_message(
    arguments: list[str], complaint: str
) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "orthosis_services.recorder", *arguments],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert result.returncode == 2
    assert complaint in result.stderr
