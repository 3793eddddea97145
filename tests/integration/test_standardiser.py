"""The feature standardiser as a real process over a real Zenoh router: live features equal
the offline feature stage exactly (two devices at once, through the real gateway), bad
samples are rejected and cost nothing else, model announcements are adopted between ticks,
a silent modality is reported."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from numpy.typing import NDArray

from orthosis.algorithm.methods import train
from orthosis.datasets import roam_csv
from orthosis.features.feature_stage import EmgKind, FeatureSpec, assemble_features
from orthosis.model.model_file import Model, save_model
from orthosis.sim.simulated_subject import SimulatedStreams, SimulatedSubject, calibration_recording
from orthosis.wire import keys
from orthosis.wire.keys import Modality
from orthosis.wire.messages import (
    Event,
    FeatureVector,
    Message,
    ModelAnnouncement,
    encode,
)
from orthosis_services.gateway.pacing import RealtimePacer
from orthosis_services.gateway.simulated_source import readings_of
from orthosis_services.gateway.sources import EmgReading, LabelReading, Reading, ScalarReading
from orthosis_services.recordings.sensor_readings import reading_message
from tests.integration.conftest import Collect, Collector, StartService, put_message

MS = 1_000_000
BLOCK = zenoh.CongestionControl.BLOCK  # the test's own bursts must not be dropped


def model_file(
    tmp_path: Path, method: str, emg_kind: EmgKind = "envelope", seed: int = 1
) -> tuple[Model, Path]:
    model = train(method, calibration_recording(seed, emg_kind=emg_kind), seed=seed)  # type: ignore[arg-type]
    path = tmp_path / f"{method}-{emg_kind}-{seed}.json"
    save_model(model, path)
    return model, path


def offline(model: Model, streams: SimulatedStreams) -> tuple[list[int], NDArray[np.float64]]:
    """Tick indices and standardised features by the batch feature stage."""
    names = model.feature_names
    spec = FeatureSpec(
        emg_kind=streams.emg_kind,
        motor="motor" in names,
        joint_angle="d_joint" in names,
        pressure="d_pressure" in names,
    )
    features, tick_times = assemble_features(
        spec,
        streams.emg,
        motor=streams.motor if spec.motor else None,
        joint_angle=streams.joint_angle if spec.joint_angle else None,
        pressure=streams.pressure if spec.pressure else None,
    )
    columns = [spec.feature_names.index(name) for name in names]
    ticks = (tick_times // (10 * MS)).tolist()
    return ticks, model.standardiser.transform(features[:, columns])


def collect_features(collector: Collector[FeatureVector], last_tick: int) -> list[FeatureVector]:
    collector.expect(lambda v: v.seq == last_tick, what=f"features of tick {last_tick}")
    return collector.seen + collector.drain()


def assert_features(
    vectors: list[FeatureVector], model: Model, ticks: list[int], expected: NDArray[np.float64]
) -> None:
    assert [v.seq for v in vectors] == ticks
    assert [v.sensor_time_ns for v in vectors] == [t * 10 * MS for t in ticks]
    assert all(v.feature_names == list(model.feature_names) for v in vectors)
    assert all(v.model_version == model.version for v in vectors)
    # Exact: the same float operations, and JSON round-trips floats exactly.
    assert [v.features for v in vectors] == expected.tolist()


def start_standardiser(
    start_service: StartService, devices: list[str], model_path: Path, *args: str
) -> None:
    device_args = [arg for device in devices for arg in ("--device", device)]
    start_service(
        "standardiser", "standardiser", devices, *device_args, "--model", str(model_path),
        "--no-query-model", *args,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("method", "emg_kind"), [("sm-partial", "envelope"), ("se-partial", "raw")]
)
def test_live_features_equal_the_offline_feature_stage_for_two_devices(
    collect: Collect, start_service: StartService, tmp_path: Path, method: str, emg_kind: EmgKind
) -> None:
    model, path = model_file(tmp_path, method, emg_kind)
    d1 = collect(keys.features("d1"), FeatureVector)
    d2 = collect(keys.features("d2"), FeatureVector)
    start_standardiser(start_service, ["d1", "d2"], path)
    start_service(
        "gateway", "gateway", ["d1", "d2"], "--device", "d1", "--device", "d2", "--seed", "1",
        "--emg-kind", emg_kind, "--duration-s", "3", "--pacing", "realtime", "--speed", "5",
        "--wait-for", "standardiser",
    )  # fmt: skip
    for collector, seed in ((d1, 1), (d2, 2)):
        ticks, expected = offline(model, SimulatedSubject(seed).session(3.0, emg_kind=emg_kind))
        vectors = collect_features(collector, ticks[-1])
        assert all(v.device == collector.key_expr.split("/")[1] for v in vectors)
        assert_features(vectors, model, ticks, expected)


class Messages:
    """Readings of one device as the gateway's messages: one seq per topic."""

    def __init__(self, device: str) -> None:
        self.device = device
        self.seqs: dict[str, int] = {}

    def message(self, reading: Reading, **changes: Any) -> tuple[str, Message]:
        """The next message of the reading's topic as the gateway publishes it, with
        ``changes`` to its fields (validated: only a valid message can be made here)."""
        topic = "label" if isinstance(reading, LabelReading) else (
            "emg" if isinstance(reading, EmgReading) else reading.modality.value
        )  # fmt: skip
        seq = self.seqs.get(topic, 0)
        self.seqs[topic] = seq + 1
        key, message = reading_message(self.device, seq, reading)
        return key, type(message).model_validate(message.model_dump() | changes)


class SamplePublisher(Messages):
    """Publishes readings of one device as the gateway would."""

    def __init__(self, session: zenoh.Session, device: str) -> None:
        super().__init__(device)
        self.session = session

    def put(self, key: str, message: Message | bytes) -> None:
        payload = message if isinstance(message, bytes) else encode(message)
        put_message(self.session, key, payload, congestion_control=BLOCK)

    def publish(self, readings: list[Reading]) -> None:
        for reading in readings:
            self.put(*self.message(reading))


class Events:
    def __init__(self, collect: Collect, device: str) -> None:
        self.collector: Collector[Event] = collect(keys.events(device), Event)

    def expect(self, kind: str, **details: object) -> Event:
        return self.collector.expect(
            lambda e: e.kind == kind and all(e.details.get(k) == v for k, v in details.items()),
            what=f"{kind} event {details}",
        )


def edited(message: Message, **changes: Any) -> bytes:
    """``message`` as JSON with fields replaced by what the schema forbids (``json`` writes
    a float NaN as ``NaN``, which the schema refuses)."""
    document = json.loads(encode(message))
    return json.dumps(document | changes).encode()


def test_bad_samples_are_rejected_counted_and_lose_nothing_else(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    model, path = model_file(tmp_path, "sm-partial")
    features = collect(keys.features("d1"), FeatureVector)
    events = Events(collect, "d1")
    start_standardiser(start_service, ["d1"], path)
    streams = SimulatedSubject(1).session(1.0)
    publisher = SamplePublisher(session, "d1")
    emg_key = keys.sensor("d1", Modality.EMG)
    bad: dict[int, tuple[str, str, Callable[[EmgReading], tuple[str, Message | bytes]]]] = {
        10: ("non_finite", "sensors/emg", lambda r: (emg_key, edited(
            publisher.message(r)[1], emg=[float("nan"), *r.emg[1:]]))),
        12: ("wrong_length", "sensors/emg", lambda r: (emg_key, edited(
            publisher.message(r)[1], emg=list(r.emg[:7])))),
        14: ("unknown_device", "sensors/emg", lambda r: (emg_key, publisher.message(
            r, device="ghost")[1])),
        16: ("time_went_backwards", "sensors/emg", lambda r: publisher.message(
            r, sensor_time_ns=r.sensor_time_ns - 30 * MS)),
        18: ("time_jump", "sensors/emg", lambda r: publisher.message(
            r, sensor_time_ns=r.sensor_time_ns + 60_000 * MS)),
        20: ("wrong_emg_kind", "sensors/emg", lambda r: publisher.message(r, kind="raw")),
        22: ("time_went_backwards", "sensors/motor", lambda r: publisher.message(
            ScalarReading(0, Modality.MOTOR, 1.0))),
        24: ("duplicate_seq", "sensors/emg", lambda r: (emg_key, publisher.message(
            r, seq=publisher.seqs["emg"] - 1)[1])),
    }  # fmt: skip
    emg_count = 0
    for reading in readings_of(streams):
        publisher.publish([reading])
        if isinstance(reading, EmgReading):
            if emg_count in bad:
                reason, topic, make = bad[emg_count]
                publisher.put(*make(reading))
                event = events.expect("rejected", reason=reason, topic=topic)
                assert event.details["count"] == 1
            emg_count += 1
    ticks, expected = offline(model, streams)
    assert_features(collect_features(features, ticks[-1]), model, ticks, expected)


class MidStream:
    """A standardiser of ``model`` for d1 that has had the first half second of a subject's
    streams: announcements made now apply from the second half on."""

    def __init__(
        self, session: zenoh.Session, collect: Collect, start_service: StartService,
        model: Model, path: Path,
    ) -> None:  # fmt: skip
        self.model = model
        self.features = collect(keys.features("d1"), FeatureVector)
        self.events = Events(collect, "d1")
        start_standardiser(start_service, ["d1"], path)
        self.streams = SimulatedSubject(1).session(1.0)
        self.readings = readings_of(self.streams)
        self.half = next(i for i, r in enumerate(self.readings) if r.sensor_time_ns > 500 * MS)
        self.publisher = SamplePublisher(session, "d1")
        self.publisher.publish(self.readings[: self.half])
        self.before = collect_features(self.features, 50)

    def announce(self, version: int, document: dict[str, Any]) -> None:
        announcement = ModelAnnouncement(
            device="d1", model_version=version, oracle_updates=0, sensor_time_ns=500 * MS,
            tick=50, model=document,
        )  # fmt: skip
        self.publisher.put(keys.model("d1"), announcement)

    def second_half(self) -> tuple[list[FeatureVector], list[int], NDArray[np.float64]]:
        """Every vector, the tick indices and the unstandardised features of both halves."""
        self.publisher.publish(self.readings[self.half :])
        ticks, _ = offline(self.model, self.streams)
        _, unstandardised = offline(identity_model(self.model), self.streams)
        return collect_features(self.features, ticks[-1]), ticks, unstandardised


def test_model_announcements_are_adopted_between_ticks_and_bad_ones_rejected(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    model, path = model_file(tmp_path, "sm-partial")
    other, _ = model_file(tmp_path, "sm-partial", seed=2)  # other statistics, same features
    restored = Model(other.document.model_copy(update={"model_version": 4}))
    emg_only = train("se-partial", roam_csv.emg_only(calibration_recording(1)))
    emg_only = Model(emg_only.document.model_copy(update={"model_version": 3}))  # newer
    stream = MidStream(session, collect, start_service, model, path)
    stream.announce(9, {})
    stream.events.expect("rejected", reason="invalid_model", topic="model")
    stream.announce(emg_only.version, json.loads(emg_only.to_json()))
    stream.events.expect("rejected", reason="feature_mismatch", topic="model")
    stream.announce(restored.version, json.loads(restored.to_json()))
    adopted = stream.events.expect("model_adopted", model_version=4)
    assert adopted.details["statistics_changed"] is True
    vectors, ticks, unstandardised = stream.second_half()
    n = len(stream.before)
    assert_features(vectors[:n], model, ticks[:n], model.standardiser.transform(unstandardised[:n]))
    # From the next tick on: the restored model's statistics on the same features.
    assert_features(
        vectors[n:], restored, ticks[n:], restored.standardiser.transform(unstandardised[n:])
    )


def test_an_older_model_version_announced_late_is_ignored(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    model, path = model_file(tmp_path, "sm-partial")
    other, _ = model_file(tmp_path, "sm-partial", seed=2)  # a recalibration: other statistics
    newer = Model(other.document.model_copy(update={"model_version": 3}))
    older = Model(identity_model(other).document.model_copy(update={"model_version": 2}))
    stream = MidStream(session, collect, start_service, model, path)
    stream.announce(3, json.loads(newer.to_json()))
    stream.events.expect("model_adopted", model_version=3)
    stream.announce(2, json.loads(older.to_json()))  # a lagging queryable's reply, say
    stream.announce(9, {})  # handled after version 2 (same key, same order): a marker
    stream.events.expect("rejected", reason="invalid_model", topic="model")
    adopted = [e for e in stream.events.collector.seen if e.kind == "model_adopted"]
    assert [e.details["model_version"] for e in adopted] == [3]
    vectors, ticks, unstandardised = stream.second_half()
    n = len(stream.before)
    # Version 3's statistics to the end: version 2 came too late to matter.
    assert_features(vectors[n:], newer, ticks[n:], newer.standardiser.transform(unstandardised[n:]))


def identity_model(model: Model) -> Model:
    """``model`` with mean 0 and scale 1: its features are the unstandardised ones."""
    d = len(model.feature_names)
    standardiser = {"mean": [0.0] * d, "scale": [1.0] * d}
    return Model(
        model.document.model_copy(
            update={"standardiser": model.document.standardiser.model_copy(update=standardiser)}
        )
    )


def test_a_silent_modality_is_reported_as_stalled(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    _, path = model_file(tmp_path, "sm-partial")
    features = collect(keys.features("d1"), FeatureVector)
    events = Events(collect, "d1")
    start_standardiser(start_service, ["d1"], path, "--alignment-lateness-ms", "50")
    streams = SimulatedSubject(1).session(10.0)
    no_imu = [
        r for r in readings_of(streams)
        if not (isinstance(r, ScalarReading) and r.modality == Modality.IMU)
    ]  # fmt: skip
    publisher = SamplePublisher(session, "d1")
    # Stalled takes 50 ms of sensor time behind and 50 ms of silence while the rest flows:
    # publish like a device replayed at 10x until the event comes (or the session is over).
    pacer, never = RealtimePacer(speed=10.0), threading.Event()
    stalled = None
    for reading in no_imu:
        pacer.wait_until_due(reading.sensor_time_ns, never)
        publisher.publish([reading])
        if isinstance(reading, EmgReading):
            drained = events.collector.drain()
            stalled = next((e for e in drained if e.kind == "modality_stalled"), None)
            if stalled is not None:
                break
    assert stalled is not None, "no modality_stalled event"
    assert stalled.details == {"modality": "imu"}
    assert stalled.severity == "warning"
    assert features.drain() == []  # no tick without every modality the model needs
