"""The ``Acknowledgement`` schema (round trip, bad input refused naming the field), the
fingerprint of a rejected announcement, and how the control plane judges what it receives."""

from __future__ import annotations

import json
from typing import Any

import pytest

from orthosis.algorithm.methods import train
from orthosis.errors import InvalidInputError
from orthosis.intents import Intent
from orthosis.model.model_lineage import announcement_of, model_fingerprint
from orthosis.wire.messages import (
    AcknowledgedConfig,
    AcknowledgedModel,
    Acknowledgement,
    IntentMessage,
    ModelAnnouncement,
    decode,
    encode,
)
from orthosis.wire.topic_schemas import schema_of_topic
from orthosis_services.bus.acknowledgements import document_fingerprint
from orthosis_services.control_plane.confirmations import (
    Expectation,
    judge_config,
    judge_model,
)
from orthosis_services.control_plane.errors import ChangeRejectedError, NotAcknowledgedError
from tests.unit.test_model_file import synthetic_recording

FINGERPRINT = "ab" * 32
OTHER = "cd" * 32


def ack(subject: AcknowledgedConfig | AcknowledgedModel, reason: str | None = None,
        service: str = "inference") -> Acknowledgement:  # fmt: skip
    return Acknowledgement(
        device="d1", service=service, subject=subject,
        outcome="applied" if reason is None else "rejected", reason=reason,
        text="rejected: because" if reason else "in force", wall_time_ns=1,
    )  # fmt: skip


def config(version: int, reason: str | None = None, service: str = "inference") -> Acknowledgement:
    return ack(AcknowledgedConfig(config_version=version), reason, service)


def model(
    version: int, fingerprint: str = FINGERPRINT, reason: str | None = None
) -> Acknowledgement:
    return ack(AcknowledgedModel(model_version=version, fingerprint=fingerprint), reason)


def intent(config_version: int) -> IntentMessage:
    return IntentMessage(
        device="d1", seq=0, sensor_time_ns=0, intent=Intent.RELAX,
        ensemble_probabilities=[1.0, 0.0, 0.0], model_version=0, config_version=config_version,
    )  # fmt: skip


@pytest.mark.parametrize(
    "message",
    [config(3), config(2, "stale_config_version"), model(7), model(7, OTHER, "incompatible_model")],
)
def test_acknowledgements_round_trip_and_are_the_ack_topic_schema(message: Acknowledgement) -> None:
    assert decode(Acknowledgement, encode(message)) == message
    assert schema_of_topic("ack") is Acknowledgement


def wire(**changes: Any) -> bytes:
    document = json.loads(encode(model(7)))
    document.update(changes)
    return json.dumps(document).encode()


@pytest.mark.parametrize(
    ("payload", "named"),
    [
        (wire(subject={"kind": "snapshot", "model_version": 7}), "'subject'"),
        (wire(subject={"kind": "model", "model_version": 7}), "'subject.model.fingerprint'"),
        (wire(subject={"kind": "model", "model_version": 7, "fingerprint": "xyz"}),
         "'subject.model.fingerprint'"),
        (wire(subject={"kind": "config", "config_version": -1}),
         "'subject.config.config_version'"),
        (wire(outcome="maybe"), "'outcome'"),
        (wire(outcome="rejected"), "a rejection needs a reason"),
        (wire(reason="stale"), "an application has none"),
        (wire(unit="ms"), "'unit'"),
        (wire(schema_version=2), "'schema_version'"),
        (b"[1, 2]", "<message>"),
    ],
)  # fmt: skip
def test_bad_acknowledgements_are_refused_naming_the_field(payload: bytes, named: str) -> None:
    with pytest.raises(InvalidInputError, match="Acknowledgement") as refused:
        decode(Acknowledgement, payload)
    assert named in str(refused.value)


def test_a_rejected_announcement_is_named_by_the_fingerprint_its_deployer_computed() -> None:
    trained = train("sm-partial", synthetic_recording(0, n=300), seed=0)
    carried = decode(ModelAnnouncement, encode(announcement_of(trained, "d1")))  # as on the bus
    assert document_fingerprint(carried.model) == model_fingerprint(trained)


def test_a_config_is_confirmed_by_its_ack_or_a_later_one_and_refused_only_by_its_own() -> None:
    judge = judge_config(3)
    assert judge(config(2)) is False  # an older one applied: not yet
    assert judge(config(3)) is True
    assert judge(config(4)) is True
    assert judge(intent(3)) is True  # an intent already carrying it
    assert judge(config(3, "stale_config_version")) == "rejected: because"
    assert judge(config(2, "stale_config_version")) is None  # someone else's
    assert judge(config(3, service="oracle")) is None  # only inference confirms
    assert judge(model(3)) is None


def test_a_model_is_confirmed_only_by_that_very_model() -> None:
    judge = judge_model(5, FINGERPRINT)
    assert judge(model(4)) is None
    assert judge(model(5)) is True
    assert judge(intent(9)) is None  # an intent names no model
    other = judge(model(5, OTHER))
    assert isinstance(other, str)
    assert "another model as version 5" in other
    assert isinstance(judge(model(6)), str)  # a later model first: ours is not in force
    assert judge(model(5, reason="incompatible_model")) == "rejected: because"
    assert judge(model(5, OTHER, reason="incompatible_model")) is None  # not ours
    assert judge(config(5)) is None


def test_an_expectation_keeps_its_first_verdict_and_times_out_naming_the_change() -> None:
    refused = Expectation("d1", judge_config(3))
    refused.observe(config(3, "stale_config_version"))
    refused.observe(config(3))  # too late: the refusal stands
    with pytest.raises(ChangeRejectedError, match="inference refused config 3: rejected"):
        refused.wait(0.0, "config 3")
    confirmed = Expectation("d1", judge_config(3))
    confirmed.observe(config(3))
    confirmed.wait(0.0, "config 3")
    silent = Expectation("d1", judge_config(3))
    silent.observe(config(1))
    with pytest.raises(NotAcknowledgedError, match="did not confirm config 3 within 0 s"):
        silent.wait(0.0, "config 3")
