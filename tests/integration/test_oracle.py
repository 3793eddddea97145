"""Inference and oracle as real processes together: a lockstep stream reproduces the offline
batch engine exactly, updates included; devices never mix; bad learner outputs are refused; a
killed oracle neither stops inference nor loses the model version, and a restarted inference
resumes from the oracle's queryable."""

from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import zenoh

from orthosis.algorithm.algorithm_config import OracleSettings, Thresholds
from orthosis.algorithm.batch import StreamResult, run_stream
from orthosis.algorithm.streaming import DeviceStream, InferenceState, OracleState
from orthosis.wire import keys
from orthosis.wire.messages import (
    DeviceConfig,
    LearnerOutputs,
    ModelAnnouncement,
    OracleStatus,
    encode,
)
from tests.integration.conftest import Collect, Collector, ServiceProcess, StartService
from tests.integration.test_inference import (
    Device,
    Scenario,
    commands_of,
    of_tick,
    put,
    scenario,
    start_inference,
)


def start_oracle(
    start_service: StartService, devices: list[str], model: Path | None, *args: str
) -> ServiceProcess:
    device_args = [arg for device in devices for arg in ("--device", device)]
    model_args = ["--model", str(model)] if model is not None else []
    return start_service("oracle", "oracle", devices, *device_args, *model_args, *args)


def offline(case: Scenario) -> StreamResult:
    return run_stream(case.model.ensemble, case.model.document.algorithm, case.features)


def versions_expected(result: StreamResult, ticks: int) -> list[int]:
    """The model version in force at each tick: an update after tick T applies from T+1."""
    return [sum(1 for t in result.update_ticks if t < seq) for seq in range(ticks)]


def test_lockstep_inference_and_oracle_reproduce_the_offline_engine(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    case = scenario(tmp_path, "dssm-partial", ticks=700)
    reference = offline(case)
    assert len(reference.update_ticks) >= 4  # the drifting stream makes the oracle work
    d1 = Device(session, collect, "d1")
    statuses: Collector[OracleStatus] = collect(keys.oracle_status("d1"), OracleStatus)
    announcements: Collector[ModelAnnouncement] = collect(keys.model("d1"), ModelAnnouncement)
    start_oracle(start_service, ["d1"], case.path)
    start_inference(start_service, ["d1"], case.path, "--lockstep")

    intents = [d1.tick(seq, row, case.model.feature_names) for seq, row in enumerate(case.features)]
    assert [m.intent for m in intents] == reference.intents.tolist()
    assert commands_of(intents) == reference.commands.tolist()
    assert [m.ensemble_probabilities for m in intents] == reference.ensemble.T.tolist()
    assert [m.model_version for m in intents] == versions_expected(reference, len(intents))
    assert intents[-1].oracle_updates == reference.oracle_updates

    last = of_tick(statuses, len(intents) - 1)
    assert last.model_version == last.oracle_updates == reference.oracle_updates
    statuses.drain()
    assert [s.seq for s in statuses.seen] == list(range(len(intents)))  # one per tick
    d1.events.drain()
    updates = [e for e in d1.events.seen if e.kind == "model_updated"]
    assert sorted({e.details["tick"] for e in updates}) == list(reference.update_ticks)
    assert all(sum(e.details["samples_per_learner"]) >= 200 for e in updates)
    announcements.drain()
    assert [a.tick for a in announcements.seen] == list(reference.update_ticks)
    final = announcements.seen[-1]
    assert final.model["learners"][0]["class_counts"] == (
        reference.final_ensemble.learners[0].class_counts.tolist()
    )


def test_two_devices_never_mix(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    adaptive = scenario(tmp_path, "dssm-partial", ticks=450, name="d1")
    static = scenario(tmp_path, "sm-partial", seed=1, ticks=450, name="d2")
    cases = {"d1": adaptive, "d2": static}
    devices = {name: Device(session, collect, name) for name in cases}
    statuses = {name: collect(keys.oracle_status(name), OracleStatus) for name in cases}
    models = [f"--device-model={name}={case.path}" for name, case in cases.items()]
    start_oracle(start_service, ["d1", "d2"], None, *models)
    start_inference(start_service, ["d1", "d2"], None, *models, "--lockstep")
    # The same seq on both, published back to back: sequences and states are per device.
    for seq in range(450):
        for name, case in cases.items():
            devices[name].publish(seq, case.features[seq], case.model.feature_names)
        for name in cases:
            devices[name].intent(seq)
    for name, case in cases.items():
        reference = offline(case)
        intents = devices[name].intents.seen
        assert [m.device for m in intents] == [name] * 450
        assert [m.intent for m in intents] == reference.intents.tolist(), name
        assert [m.model_version for m in intents] == versions_expected(reference, 450), name
    assert offline(adaptive).oracle_updates >= 2
    last = {name: of_tick(statuses[name], 449) for name in cases}
    assert last["d1"].model_version == offline(adaptive).oracle_updates
    assert (last["d2"].model_version, last["d2"].pooled_samples) == (0, 0)  # static: no oracle
    for name in cases:
        devices[name].events.drain()
        events = devices[name].events.seen
        assert all(e.device == name for e in events)
        assert not any(e.kind == "rejected" for e in events)
    assert not any(e.kind == "model_updated" for e in devices["d2"].events.seen)


def learner_outputs(case: Scenario, ticks: int) -> list[LearnerOutputs]:
    """What inference would publish for the first ``ticks`` ticks of the model's version 0."""
    state = InferenceState(case.model.ensemble, case.model.document.algorithm)
    messages = []
    for seq, row in enumerate(case.features[:ticks]):
        output = state.step(row, case.model.document.algorithm)
        messages.append(
            LearnerOutputs(
                device="d1",
                seq=seq,
                sensor_time_ns=seq * 10_000_000,
                model_version=0,
                config_version=0,
                features=row.tolist(),
                filtered_probabilities=output.filtered.tolist(),
                entropies=output.entropies.tolist(),
            )
        )
    return messages


def test_bad_learner_outputs_are_rejected_and_the_oracle_keeps_going(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    case = scenario(tmp_path, "dssm-partial", ticks=40)
    d1 = Device(session, collect, "d1")
    statuses: Collector[OracleStatus] = collect(keys.oracle_status("d1"), OracleStatus)
    start_oracle(start_service, ["d1"], case.path, "--event-interval-s", "0.01")
    messages = learner_outputs(case, 40)
    reference = OracleState(case.model.ensemble.size)
    settings = case.model.document.algorithm.oracle

    def accepted(message: LearnerOutputs) -> None:
        reference.observe(
            case.model.ensemble,
            np.asarray(message.features),
            np.asarray(message.filtered_probabilities),
            np.asarray(message.entropies),
            settings,
        )
        put(session, keys.learners("d1"), message)
        status = of_tick(statuses, message.seq)
        assert status.pooled_samples == reference.pooled
        assert status.model_version == 0

    for message in messages[:20]:
        accepted(message)
    assert reference.pooled > 0  # the oracle labelled some ticks
    short = messages[20].model_copy(update={"entropies": messages[20].entropies[:-1]})
    wrong_features = messages[21].model_copy(update={"features": messages[21].features[:-1]})
    nan = encode(messages[22]).replace(b'"entropies":[', b'"entropies":[NaN,', 1)
    for reason, payload in [
        ("wrong_length", encode(short)),
        ("wrong_length", encode(wrong_features)),
        ("non_finite", nan),
        ("duplicate_seq", encode(messages[19])),
        ("out_of_order_seq", encode(messages[18])),
    ]:
        put(session, keys.learners("d1"), payload)
        event = d1.event("rejected", reason=reason, topic="learners")
        assert event.service == "oracle"
    for message in messages[23:]:
        accepted(message)
    statuses.drain()
    assert [s.seq for s in statuses.seen] == [*range(20), *range(23, 40)]


def test_a_killed_oracle_neither_stops_inference_nor_loses_the_model_version(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    case = scenario(tmp_path, "dssm-partial", ticks=1000)
    names, rows = case.model.feature_names, case.features
    d1 = Device(session, collect, "d1")
    statuses: Collector[OracleStatus] = collect(keys.oracle_status("d1"), OracleStatus)
    oracle = start_oracle(start_service, ["d1"], case.path)
    # Bounded wait: long enough that a busy test machine does not time out while the oracle
    # lives, short enough to show that inference goes on without it.
    start_inference(start_service, ["d1"], case.path, "--oracle-wait-ms", "200")
    seq = 0
    while d1.tick(seq, rows[seq], names).model_version < 2:
        seq += 1
    d1.events.drain()
    before_kill = len(d1.events.seen)
    oracle.process.send_signal(signal.SIGKILL)
    assert oracle.process.wait(10) == -signal.SIGKILL
    oracle.exit_code = 0  # killed on purpose: the fixture must not count it as a failed stop
    running = d1.intents.seen[-1].model_version

    for _ in range(20):  # inference goes on, with the model it has
        seq += 1
        assert d1.tick(seq, rows[seq], names).model_version == running
    timeout = d1.event("oracle_wait_timeout", missing="status")
    assert timeout.severity == "warning"
    d1.events.drain()
    after_kill = d1.events.seen[before_kill:]
    assert sum(e.kind == "oracle_wait_timeout" for e in after_kill) == 1  # not one per tick

    start_oracle(start_service, ["d1"], case.path)
    loaded = d1.events.expect(
        lambda e: e.kind == "model_loaded" and e.service == "oracle", what="oracle start"
    )
    assert loaded.details["source"] == "queryable"
    assert loaded.details["model_version"] == running  # not reset to the file's 0
    # Inference waits for the oracle again once it hears from it (a tick or two later).
    for _ in range(50):
        seq += 1
        d1.tick(seq, rows[seq], names)
        if any(e.kind == "oracle_resumed" for e in d1.events.drain()):
            break
    else:
        raise AssertionError("inference never resumed waiting for the restarted oracle")
    status = of_tick(statuses, seq)  # from the new oracle
    assert status.model_version == running
    assert status.oracle_updates == running
    # The resumed oracle goes on updating from there.
    while d1.tick(seq + 1, rows[seq + 1], names).model_version == running:
        seq += 1
        assert seq < len(rows) - 2, "no update after the oracle's restart"
    assert d1.intents.seen[-1].model_version == running + 1


def test_a_restarted_inference_resumes_from_the_oracles_queryable(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    case = scenario(tmp_path, "dssm-partial", ticks=400)
    names, rows = case.model.feature_names, case.features
    d1 = Device(session, collect, "d1")
    start_oracle(start_service, ["d1"], case.path)
    inference = start_inference(start_service, ["d1"], case.path, "--lockstep")
    seq = 0
    while d1.tick(seq, rows[seq], names).model_version < 1:
        seq += 1
    running = d1.intents.seen[-1].model_version
    assert inference.stop() == 0
    d1.events.drain()  # the first inference's events
    start_inference(start_service, ["d1"], case.path, "--lockstep")
    loaded = d1.events.expect(
        lambda e: e.kind == "model_loaded" and e.service == "inference", what="restart"
    )
    assert loaded.details == {"model_version": running, "source": "queryable", "adapt": True}
    assert d1.tick(seq + 1, rows[seq + 1], names).model_version == running


def test_a_config_change_reaches_inference_and_oracle_at_the_same_tick(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    case = scenario(tmp_path, "dssm-partial", ticks=600)
    names, algorithm = case.model.feature_names, case.model.document.algorithm
    d1 = Device(session, collect, "d1")
    start_oracle(start_service, ["d1"], case.path)
    start_inference(start_service, ["d1"], case.path, "--lockstep")
    changed = DeviceConfig(
        device="d1",
        config_version=1,
        thresholds=Thresholds(relax=0.5, open=0.5, close=0.9),
        oracle=OracleSettings(pool_size=60),
    )
    reference = DeviceStream(case.model.ensemble, algorithm)
    changed_at = 300
    for seq, row in enumerate(case.features):
        if seq == changed_at:
            put(session, keys.config("d1"), changed)
            applied_by: set[str] = set()
            while applied_by != {"inference", "oracle"}:
                event = d1.event("config_applied", config_version=1)
                applied_by.add(event.service)
            reference.config = algorithm.model_copy(
                update={"thresholds": changed.thresholds, "oracle": changed.oracle}
            )
        expected = reference.step(row)
        message = d1.tick(seq, row, names)
        assert message.intent == expected.intent, seq
        assert message.ensemble_probabilities == expected.ensemble.tolist(), seq
        assert message.config_version == (1 if seq >= changed_at else 0)
    assert d1.intents.seen[-1].oracle_updates == reference.oracle.oracle_updates
    # Both halves of the config mattered: a later "close" and more updates with a smaller pool.
    unchanged = offline(case)
    assert [m.intent for m in d1.intents.seen] != unchanged.intents.tolist()
    assert reference.oracle.oracle_updates > unchanged.oracle_updates
