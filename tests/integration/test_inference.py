"""The inference service as a real process: exactly the offline per-sample engine on the same
features, bad feature vectors rejected and reported, config changes from the next tick.
Helpers here are shared with ``test_oracle``."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
import zenoh

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS, AlgorithmConfig, Thresholds
from orthosis.algorithm.batch import run_stream
from orthosis.algorithm.ensemble import random_subsets
from orthosis.algorithm.methods import train
from orthosis.algorithm.streaming import DeviceStream, InferenceState
from orthosis.array_types import FloatArray
from orthosis.intents import INITIAL_MOTOR_COMMAND, MotorCommand, next_motor_command
from orthosis.model.model_file import Method, Model, save_model
from orthosis.recording import ALL_FEATURE_NAMES, Recording
from orthosis.wire import keys
from orthosis.wire.messages import (
    DeviceConfig,
    Event,
    FeatureVector,
    IntentMessage,
    LearnerOutputs,
    Message,
    OracleStatus,
    encode,
)
from tests.integration.conftest import Collect, Collector, StartService, put_message
from tests.unit.stream_fixtures import SyntheticSubject

SequencedT = TypeVar("SequencedT", IntentMessage, LearnerOutputs, OracleStatus)
# --- helpers shared with test_oracle ----------------------------------------------------


@dataclass(frozen=True)
class Scenario:
    """A model trained on a synthetic subject's calibration, saved at ``path``, and a
    drifting test stream of that subject, standardised as the standardiser would publish it."""

    path: Path
    model: Model
    features: FloatArray  # (n, d)


def scenario(
    tmp_path: Path,
    method: Method,
    *,
    seed: int = 0,
    ticks: int = 600,
    name: str = "model",
    algorithm: AlgorithmConfig | None = None,
) -> Scenario:
    """With seed 0 a dssm-partial model updates about every 100 ticks of the drifting stream
    (the subject's views give the oracle confident and unconfident learners to work with)."""
    rng = np.random.default_rng(seed)
    subject = SyntheticSubject.draw(rng)
    calibration, labels = subject.stream(rng, 600, drift_scale=0.0)
    subsets = (*random_subsets(11, rng, ensemble_sizes=(3, 5)), *subject.views())
    recording = Recording(
        name=f"synthetic-{seed}",
        tick_time_ns=np.arange(600, dtype=np.int64) * TICK_PERIOD_NS,
        features=calibration,
        feature_names=ALL_FEATURE_NAMES,
        labels=labels.astype(np.int8),
    )
    model = train(method, recording, seed=seed, subsets=subsets, algorithm=algorithm)
    path = tmp_path / f"{name}.json"
    save_model(model, path)
    # Drift over 1500 ticks as in the engine tests; the test uses the first ``ticks``.
    stream, _ = subject.stream(rng, max(ticks, 1500), drift_scale=1.0)
    return Scenario(path, model, model.standardiser.transform(stream)[:ticks])


def feature_vector(device: str, seq: int, row: FloatArray, names: tuple[str, ...]) -> FeatureVector:
    return FeatureVector(
        device=device,
        seq=seq,
        sensor_time_ns=seq * TICK_PERIOD_NS,
        feature_names=list(names),
        features=row.tolist(),
        model_version=0,
    )


def of_tick(collector: Collector[SequencedT], seq: int) -> SequencedT:
    """The message of tick ``seq`` on a per-tick topic."""
    return collector.expect(lambda m: m.seq == seq, what=f"tick {seq}")


def put(session: zenoh.Session, key: str, message: Message | bytes) -> None:
    put_message(session, key, message)


class Device:
    """Publishes one device's feature vectors and collects what the services publish for it
    (collectors exist before the services start, so start-up events are seen too)."""

    def __init__(self, session: zenoh.Session, collect: Collect, device: str) -> None:
        self.device = device
        self.session = session
        self.intents: Collector[IntentMessage] = collect(keys.intent(device), IntentMessage)
        self.learners: Collector[LearnerOutputs] = collect(keys.learners(device), LearnerOutputs)
        self.events: Collector[Event] = collect(keys.events(device), Event)

    def publish(self, seq: int, row: FloatArray, names: tuple[str, ...]) -> None:
        put(self.session, keys.features(self.device), feature_vector(self.device, seq, row, names))

    def intent(self, seq: int) -> IntentMessage:
        return of_tick(self.intents, seq)

    def tick(self, seq: int, row: FloatArray, names: tuple[str, ...]) -> IntentMessage:
        """Lockstep: publish one tick and wait for its intent."""
        self.publish(seq, row, names)
        return self.intent(seq)

    def event(self, kind: str, timeout_s: float = 10.0, **details: object) -> Event:
        return self.events.expect(
            lambda e: e.kind == kind and all(e.details.get(k) == v for k, v in details.items()),
            what=f"{kind} event {details}",
            timeout_s=timeout_s,
        )


def start_inference(
    start_service: StartService, devices: list[str], model: Path | None, *args: str
) -> Any:
    device_args = [arg for device in devices for arg in ("--device", device)]
    model_args = ["--model", str(model)] if model is not None else []
    return start_service("inference", "inference", devices, *device_args, *model_args, *args)


def commands_of(intents: list[IntentMessage]) -> list[MotorCommand]:
    commands, command = [], INITIAL_MOTOR_COMMAND
    for message in intents:
        command = next_motor_command(message.intent, command)
        commands.append(command)
    return commands


def test_static_model_gives_exactly_the_offline_per_sample_results(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    case = scenario(tmp_path, "sm-partial", ticks=400)
    names = case.model.feature_names
    d1 = Device(session, collect, "d1")
    start_inference(start_service, ["d1"], case.path)
    loaded = d1.event("model_loaded")
    assert loaded.details == {"model_version": 0, "source": "file", "adapt": False}

    reference = DeviceStream(case.model.ensemble, case.model.document.algorithm)
    intents = []
    for seq, row in enumerate(case.features):
        expected = reference.step(row)
        message = d1.tick(seq, row, names)
        learners = of_tick(d1.learners, seq)
        assert message.intent == expected.intent, seq
        assert message.ensemble_probabilities == expected.ensemble.tolist(), seq
        assert learners.filtered_probabilities == expected.filtered.tolist(), seq
        assert learners.entropies == expected.entropies.tolist(), seq
        assert learners.features == row.tolist()
        assert (message.model_version, message.config_version, message.oracle_updates) == (0, 0, 0)
        assert message.sensor_time_ns == seq * TICK_PERIOD_NS
        intents.append(message)
    offline = DeviceStream(case.model.ensemble, case.model.document.algorithm)
    commands = commands_of(intents)
    assert commands == [offline.step(row).command for row in case.features]
    assert len(set(commands)) == 2  # the stream exercised both commands


def _with(payload: bytes, old: bytes, new: bytes) -> bytes:
    assert old in payload
    return payload.replace(old, new, 1)


def test_bad_feature_vectors_are_rejected_counted_and_reported(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    case = scenario(tmp_path, "sm-partial", ticks=10)
    names, rows, algorithm = case.model.feature_names, case.features, case.model.document.algorithm
    d1 = Device(session, collect, "d1")
    start_inference(start_service, ["d1"], case.path, "--event-interval-s", "0.01")
    reference = InferenceState(case.model.ensemble, algorithm)

    def in_step(seq: int) -> None:
        expected = reference.step(rows[seq], algorithm)
        message = d1.tick(seq, rows[seq], names)
        assert message.intent == expected.intent
        assert message.ensemble_probabilities == expected.ensemble.tolist()

    in_step(0)

    # Each bad vector has a seq of its own: the inbox's sequence check runs before the
    # handler's checks, so a vector the handler refuses has still used up its seq number.
    def good(seq: int) -> bytes:
        return encode(feature_vector("d1", seq, rows[1], names))

    bad: list[tuple[str, bytes]] = [
        ("wrong_length", encode(feature_vector("d1", 1, rows[1][:-1], names[:-1]))),
        ("wrong_length", _with(good(2), b'"features":[', b'"features":[0.5,')),
        ("wrong_feature_names", encode(feature_vector("d1", 3, rows[1], (*names[1:], names[0])))),
        ("non_finite", _with(good(4), b'"features":[', b'"features":[NaN,')),
        ("unknown_device", encode(feature_vector("ghost", 4, rows[1], names))),
        ("not_json", b"{garbage"),
    ]
    for reason, payload in bad:
        put(session, keys.features("d1"), payload)
        event = d1.event("rejected", reason=reason, topic="features")
        assert event.severity == "warning"
        assert event.service == "inference"
    counts = [
        e.details["count"] for e in d1.events.seen if e.details.get("reason") == "wrong_length"
    ]
    assert counts == [1, 2]  # counted per device, topic and reason
    in_step(4)  # none of the bad ones touched the state
    in_step(5)
    d1.publish(5, rows[5], names)
    d1.event("rejected", reason="duplicate_seq")
    d1.publish(4, rows[4], names)
    d1.event("rejected", reason="out_of_order_seq")
    in_step(6)  # the service kept going
    d1.intents.drain()
    assert [m.seq for m in d1.intents.seen] == [0, 4, 5, 6]


def test_a_config_change_applies_from_the_next_tick(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    case = scenario(tmp_path, "sm-partial", ticks=600)  # intent changes at 256 and 541
    names, algorithm = case.model.feature_names, case.model.document.algorithm
    d1 = Device(session, collect, "d1")
    start_inference(start_service, ["d1"], case.path)
    # Thresholds no ensemble output reaches: from the change on, the intent holds.
    strict = DeviceConfig(
        device="d1", config_version=3, thresholds=Thresholds(relax=1.0, open=1.0, close=1.0)
    )
    reference = InferenceState(case.model.ensemble, algorithm)
    changed_at = 400
    config = algorithm
    for seq, row in enumerate(case.features):
        if seq == changed_at:
            put(session, keys.config("d1"), strict)
            applied = d1.event("config_applied", config_version=3)
            assert applied.details["thresholds"] == {"relax": 1.0, "open": 1.0, "close": 1.0}
            config = algorithm.model_copy(update={"thresholds": strict.thresholds})
        expected = reference.step(row, config)
        message = d1.tick(seq, row, names)
        assert message.intent == expected.intent, seq
        assert message.config_version == (3 if seq >= changed_at else 0)
    intents = [m.intent for m in d1.intents.seen]
    assert set(intents[changed_at:]) == {intents[changed_at - 1]}
    unchanged = run_stream(case.model.ensemble, algorithm, case.features).intents
    assert set(unchanged[changed_at:].tolist()) != {intents[changed_at - 1]}  # it mattered
    assert len(set(intents[:changed_at])) > 1
    # An older config is refused and reported; the applied one stays.
    put(session, keys.config("d1"), DeviceConfig(device="d1", config_version=2))
    d1.event("rejected", reason="stale_config_version", topic="config")
    assert d1.tick(600, case.features[0], names).config_version == 3


@pytest.mark.parametrize("module", ["inference", "oracle"])
def test_bad_settings_and_bad_model_files_exit_at_once(module: str, tmp_path: Path) -> None:
    """Settings errors are usage errors (2); a model file that cannot be loaded is 1. Neither
    needs a router: both are found before any session is opened."""
    command = [sys.executable, "-m", f"orthosis_services.{module}", "--device", "d1"]
    no_model = subprocess.run(command, capture_output=True, timeout=60, check=False)
    assert no_model.returncode == 2
    assert b"no model for device(s) ['d1']" in no_model.stderr
    stray = [*command, "--model", "m.json", "--device-model", "d2=x.json"]
    result = subprocess.run(stray, capture_output=True, timeout=60, check=False)
    assert result.returncode == 2
    assert b"devices not served: ['d2']" in result.stderr
    broken = tmp_path / "broken.json"
    broken.write_text('{"format": "orthosis-model", "format_version": 1, "method": "magic"}')
    result = subprocess.run(
        [*command, "--model", str(broken)], capture_output=True, timeout=60, check=False
    )
    assert result.returncode == 1
    assert b"broken.json: model field 'method'" in result.stderr
