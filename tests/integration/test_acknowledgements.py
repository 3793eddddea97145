"""Acknowledgements over real Zenoh: inference acknowledges every config and model it applies
or rejects (besides its events, unchanged); the control plane confirms a change on the
acknowledgement alone — no event needed, misleading events ignored, malformed acknowledgements
rejected and counted without harm — and a real inference's confirm a change and a restore."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import httpx
import zenoh

from orthosis.model.model_file import Model, load_model
from orthosis.model.model_lineage import announcement_of, model_fingerprint
from orthosis.wire import keys
from orthosis.wire.messages import (
    AcknowledgedConfig,
    AcknowledgedModel,
    Acknowledgement,
    DeviceConfig,
    Event,
    encode,
)
from orthosis_services.bus import Delivery, Presence, publish
from orthosis_services.bus.model_source import ModelQueryable
from tests.integration.conftest import Collect, Collector, StartService
from tests.integration.control_plane_harness import (
    DEVICE,
    StartControlPlane,
    model_path,
    start_control_plane,
)
from tests.integration.test_control_plane_config import CHANGED, wait_for_device
from tests.integration.test_inference import Device, put, scenario, start_inference

__all__ = ["model_path", "start_control_plane"]  # fixtures used by the tests below

FLOOD = 1000


def acknowledged(
    acks: Collector[Acknowledgement],
    subject: AcknowledgedConfig | AcknowledgedModel,
    outcome: str,
) -> Acknowledgement:
    return acks.expect(
        lambda a: a.service == "inference" and a.subject == subject and a.outcome == outcome,
        what=f"inference's {outcome} acknowledgement of {subject}",
    )


def test_inference_acknowledges_each_config_and_model_it_applies_or_rejects(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    case = scenario(tmp_path, "sm-partial", ticks=10)
    acks: Collector[Acknowledgement] = collect(keys.acknowledgement("d1"), Acknowledgement)
    d1 = Device(session, collect, "d1")
    start_inference(start_service, ["d1"], case.path)

    put(session, keys.config("d1"), DeviceConfig(device="d1", config_version=2))
    applied = acknowledged(acks, AcknowledgedConfig(config_version=2), "applied")
    assert applied.reason is None
    d1.event("config_applied", config_version=2)  # the event is still there
    put(session, keys.config("d1"), DeviceConfig(device="d1", config_version=2))
    acknowledged(acks, AcknowledgedConfig(config_version=2), "applied")  # again: it is in force
    put(session, keys.config("d1"), DeviceConfig(device="d1", config_version=1))
    stale = acknowledged(acks, AcknowledgedConfig(config_version=1), "rejected")
    assert stale.reason == "stale_config_version"
    assert "older than the applied 2" in stale.text
    d1.event("rejected", reason="stale_config_version", topic="config")

    # Another method's model is another lineage: refused, named by its fingerprint.
    foreign = scenario(tmp_path, "dssm-partial", ticks=10, name="foreign").model
    foreign = Model(foreign.document.model_copy(update={"model_version": 5}))
    put(session, keys.model("d1"), announcement_of(foreign, "d1"))
    refused = acknowledged(
        acks,
        AcknowledgedModel(model_version=5, fingerprint=model_fingerprint(foreign)),
        "rejected",
    )
    assert refused.reason == "incompatible_model"
    assert "method" in refused.text
    d1.event("rejected", reason="incompatible_model", topic="model")
    update = Model(case.model.document.model_copy(update={"model_version": 1}))
    put(session, keys.model("d1"), announcement_of(update, "d1"))
    acknowledged(
        acks, AcknowledgedModel(model_version=1, fingerprint=model_fingerprint(update)), "applied"
    )
    d1.event("model_adopted", model_version=1, fingerprint=model_fingerprint(update))


def ack_of_config(version: int, reason: str | None = None) -> Acknowledgement:
    return Acknowledgement(
        device=DEVICE, service="inference", subject=AcknowledgedConfig(config_version=version),
        outcome="applied" if reason is None else "rejected", reason=reason,
        text="in force" if reason is None else "played inference refuses it", wall_time_ns=1,
    )  # fmt: skip


def event(kind: str, **details: object) -> Event:
    return Event(
        device=DEVICE, service="inference", kind=kind, severity="info", text=kind,
        wall_time_ns=1, details=details,
    )  # fmt: skip


def rejected_ack(reason: str) -> Callable[[Event], bool]:
    return lambda e: (
        e.service == "control_plane"
        and e.kind == "rejected"
        and e.details.get("topic") == "ack"
        and e.details.get("reason") == reason
    )


def test_the_control_plane_confirms_on_the_acknowledgement_not_on_events(
    session: zenoh.Session,
    start_control_plane: StartControlPlane,
    model_path: Path,
    collect: Collect,
) -> None:
    """Inference is played on the real bus: it answers with acknowledgements only, floods
    the events topic, or contradicts the acknowledgement with an event. Matching events (the
    old way) would time out on the first change and confirm the second."""
    running = load_model(model_path)
    queryable = ModelQueryable(session, DEVICE, announcement_of(running, DEVICE))
    presence = Presence(session, "inference", [DEVICE])
    configs = collect(keys.config(DEVICE), DeviceConfig)
    events = collect(keys.events(DEVICE), Event)
    ack_key = keys.acknowledgement(DEVICE)
    try:
        control_plane = start_control_plane()
        wait_for_device(control_plane, {"inference"})
        # Malformed acknowledgements are rejected and counted; nothing else happens.
        session.put(ack_key, b'{"schema_version": 1, "device": "d1", "outcome": "applied"}')
        stranger = ack_of_config(1).model_copy(update={"device": "d2"})
        session.put(ack_key, encode(stranger))
        for reason in ("missing_field", "unknown_device"):
            rejection = events.expect(
                rejected_ack(reason), what=f"the control plane rejecting an ack ({reason})"
            )
            assert rejection.details["count"] == 1
        url = f"/api/devices/{DEVICE}/thresholds"
        with control_plane.client() as client, ThreadPoolExecutor(1) as pool:
            answer: Future[httpx.Response] = pool.submit(client.put, url, json=CHANGED)
            configs.expect(lambda c: c.config_version == 1, what="config version 1")
            for n in range(FLOOD):  # a busy events topic, and no config_applied on it
                publish(session, keys.events(DEVICE), event("noise", n=n), Delivery.TELEMETRY)
            publish(session, ack_key, ack_of_config(1), Delivery.ACKNOWLEDGEMENT)
            confirmed = answer.result(60.0)
            assert confirmed.status_code == 200, confirmed.text
            assert confirmed.json() == {"config_version": 1, "applied_version": 1}
            assert client.get(f"/api/devices/{DEVICE}/config").json()["applied_version"] == 1

            answer = pool.submit(client.put, url, json={**CHANGED, "open": 0.5})
            configs.expect(lambda c: c.config_version == 2, what="config version 2")
            # An event saying it was applied, an acknowledgement saying it was not.
            publish(session, keys.events(DEVICE), event("config_applied", config_version=2),
                    Delivery.STATE)  # fmt: skip
            publish(session, ack_key, ack_of_config(2, "stale_config_version"),
                    Delivery.ACKNOWLEDGEMENT)  # fmt: skip
            refused = answer.result(60.0)
            assert refused.status_code == 409, refused.text
            assert "played inference refuses it" in refused.json()["detail"]
            audit = [entry["action"] for entry in client.get("/api/audit").json()]
            assert audit == ["set_thresholds", "set_thresholds", "config_unconfirmed"]
    finally:
        presence.close()
        queryable.close()


def test_a_real_inference_confirms_a_change_and_a_restore_by_acknowledgement(
    start_service: StartService,
    start_control_plane: StartControlPlane,
    model_path: Path,
    collect: Collect,
) -> None:
    """No gateway: no intent flows, so only an acknowledgement can confirm."""
    acks: Collector[Acknowledgement] = collect(keys.acknowledgement(DEVICE), Acknowledgement)
    start_inference(start_service, [DEVICE], model_path)
    control_plane = start_control_plane()
    wait_for_device(control_plane, {"inference"})
    with control_plane.client() as client:
        answer = client.put(f"/api/devices/{DEVICE}/thresholds", json=CHANGED)
        assert answer.status_code == 200, answer.text
        assert answer.json() == {"config_version": 1, "applied_version": 1}
        acknowledged(acks, AcknowledgedConfig(config_version=1), "applied")

        saved = client.post(f"/api/devices/{DEVICE}/snapshots", json={"name": "baseline"})
        assert saved.status_code == 201, saved.text
        restored = client.post(f"/api/snapshots/{saved.json()['id']}/restore")
        assert restored.status_code == 200, restored.text
        assert restored.json()["model_version"] == 1
        restore = Model(load_model(model_path).document.model_copy(update={"model_version": 1}))
        acknowledged(
            acks,
            AcknowledgedModel(model_version=1, fingerprint=model_fingerprint(restore)),
            "applied",
        )
