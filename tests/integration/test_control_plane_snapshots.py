"""Model snapshots against the real pipeline: save the running model, list, fetch, compare,
restore (inference reports the restored version), delete; automatic snapshots every N oracle
updates; corrupt model data in the database refused clearly on load."""

from __future__ import annotations

import json
import sqlite3
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import httpx
import zenoh

from orthosis.model.model_file import Model, load_model
from orthosis.model.model_lineage import announcement_of, model_fingerprint, model_of
from orthosis.wire import keys
from orthosis.wire.messages import AcknowledgedModel, Acknowledgement, ModelAnnouncement
from orthosis_services.bus import Delivery, Presence, publish
from orthosis_services.bus.model_follower import fetch_announcements
from orthosis_services.bus.model_source import ModelQueryable
from tests.integration.conftest import Collect, StartService
from tests.integration.control_plane_harness import (
    DEVICE,
    MONITOR_TOKEN,
    StartControlPlane,
    start_pipeline,
)
from tests.integration.test_control_plane_config import wait_for_device
from tests.integration.test_inference import Device, scenario, start_inference
from tests.integration.test_oracle import offline, start_oracle

AUTO_EVERY = 2


def test_snapshots_are_saved_compared_restored_and_deleted(
    session: zenoh.Session,
    start_service: StartService,
    start_control_plane: StartControlPlane,
    collect: Collect,
    tmp_path: Path,
) -> None:
    # A drifting synthetic stream in lockstep: the oracle updates the model deterministically.
    case = scenario(tmp_path, "dssm-partial", ticks=700)
    updates = len(offline(case).update_ticks)
    assert updates >= 2 * AUTO_EVERY
    d1 = Device(session, collect, DEVICE)
    start_oracle(start_service, [DEVICE], case.path)
    start_inference(start_service, [DEVICE], case.path, "--lockstep")
    control_plane = start_control_plane("--snapshot-every-updates", str(AUTO_EVERY))
    wait_for_device(control_plane, {"inference", "oracle"})
    url = f"/api/devices/{DEVICE}/snapshots"
    names = case.model.feature_names
    with control_plane.client() as client:
        first = client.post(url, json={"name": "baseline", "note": "before adaptation"})
        assert first.status_code == 201, first.text
        baseline = first.json()
        assert baseline["created_by"] == "alice"
        assert baseline["automatic"] is False
        assert baseline["model_version"] == 0

        intents = [d1.tick(seq, row, names) for seq, row in enumerate(case.features)]
        assert intents[-1].oracle_updates == updates
        second = client.post(url, json={"name": "adapted"})
        assert second.status_code == 201, second.text
        adapted = second.json()
        assert adapted["model_version"] == updates
        assert adapted["oracle_updates"] == updates

        listed = client.get(url).json()
        manual = [s for s in listed if not s["automatic"]]
        assert [s["id"] for s in manual] == [baseline["id"], adapted["id"]]
        automatic = [s["oracle_updates"] for s in listed if s["automatic"]]
        assert automatic == list(range(AUTO_EVERY, updates + 1, AUTO_EVERY))

        fetched = client.get(f"/api/snapshots/{baseline['id']}").json()
        assert fetched["model"]["format"] == "orthosis-model"
        assert fetched["model"] == case.model.document.model_dump(mode="json")

        comparison = client.get(f"/api/snapshots/{baseline['id']}/compare/{adapted['id']}")
        assert comparison.status_code == 200, comparison.text
        compared = comparison.json()
        assert compared["comparable"] is True
        assert compared["model_version_difference"] == updates
        assert compared["oracle_updates_difference"] == updates
        drift = {entry["intent"]: entry for entry in compared["class_drift"]}
        assert set(drift) == {"relax", "open", "close"}
        assert max(entry["max_shift"] for entry in drift.values()) > 0.0  # the oracle moved means

        restored = client.post(f"/api/snapshots/{baseline['id']}/restore")
        assert restored.status_code == 200, restored.text
        version = restored.json()["model_version"]
        assert version == updates + 1
        adopted = d1.events.expect(
            lambda e: e.service == "inference" and e.kind == "model_adopted"
            and e.details.get("model_version") == version,
            what=f"inference adopting the restored model as version {version}",
        )  # fmt: skip
        assert adopted.details["oracle_updates"] == 0
        # The next tick runs the restored model: the baseline's learners, the new version.
        after = d1.tick(len(case.features), case.features[0], names)
        assert after.model_version == version
        assert after.oracle_updates == 0

        deleted = client.delete(f"/api/snapshots/{adapted['id']}")
        assert deleted.status_code == 200
        assert client.get(f"/api/snapshots/{adapted['id']}").status_code == 404
        assert client.delete(f"/api/snapshots/{adapted['id']}").status_code == 404
        gone = client.get(f"/api/snapshots/{adapted['id']}/compare/{baseline['id']}")
        assert gone.status_code == 404

        actions = [(e["who"], e["action"]) for e in client.get("/api/audit").json()]
        assert actions == [
            ("alice", "snapshot_saved"), ("alice", "snapshot_saved"),
            ("alice", "snapshot_restored"), ("alice", "snapshot_deleted"),
        ]  # fmt: skip

    with control_plane.client(MONITOR_TOKEN) as monitor:
        assert monitor.post(url, json={"name": "nope"}).status_code == 403
        assert monitor.post(f"/api/snapshots/{baseline['id']}/restore").status_code == 403
        assert monitor.delete(f"/api/snapshots/{baseline['id']}").status_code == 403
        assert monitor.get(url).status_code == 200


def test_corrupt_model_data_is_refused_on_load(
    session: zenoh.Session,
    start_service: StartService,
    start_control_plane: StartControlPlane,
    model_path: Path,
    tmp_path: Path,
) -> None:
    start_pipeline(start_service, model_path, with_gateway=False)
    database = tmp_path / "corrupt.sqlite3"
    control_plane = start_control_plane(database=database)
    wait_for_device(control_plane, {"inference", "oracle"})
    with control_plane.client() as client:
        saved = client.post(f"/api/devices/{DEVICE}/snapshots", json={"name": "good"}).json()
        good = client.post(f"/api/devices/{DEVICE}/snapshots", json={"name": "kept"}).json()
        # Damage one snapshot's model behind the control plane's back.
        with sqlite3.connect(database) as connection:
            (data,) = connection.execute(
                "SELECT model FROM snapshot WHERE id = ?", (saved["id"],)
            ).fetchone()
            damaged = json.loads(data)
            damaged["model"]["learners"][0]["means"] = "not a matrix"
            connection.execute(
                "UPDATE snapshot SET model = ? WHERE id = ?", (json.dumps(damaged), saved["id"])
            )
        fetched = client.get(f"/api/snapshots/{saved['id']}")
        assert fetched.status_code == 409
        assert f"snapshot {saved['id']}: stored model is invalid" in fetched.json()["detail"]
        assert "learners.0.means" in fetched.json()["detail"]
        restore = client.post(f"/api/snapshots/{saved['id']}/restore")
        assert restore.status_code == 409
        # Nothing was deployed: the services still serve the saved version.
        served = fetch_announcements(session, DEVICE, stop=threading.Event(), attempts=3)
        assert {a.model_version for a in served} == {saved["model_version"]}
        assert client.get(f"/api/snapshots/{good['id']}").status_code == 200  # the rest is fine


def test_a_restore_is_refused_when_inference_adopts_another_model_of_that_version(
    session: zenoh.Session,
    start_control_plane: StartControlPlane,
    model_path: Path,
    collect: Collect,
) -> None:
    """The race of a restore with the oracle: both announce the running version + 1 and
    inference adopts the oracle's. Inference's side is played here on the real bus (its model
    queryable, its presence, its acknowledgement) so that the order is certain."""
    running = Model(load_model(model_path).document.model_copy(update={"model_version": 3}))
    queryable = ModelQueryable(session, DEVICE, announcement_of(running, DEVICE))
    presence = Presence(session, "inference", [DEVICE])
    announced = collect(keys.model(DEVICE), ModelAnnouncement)
    try:
        control_plane = start_control_plane()
        wait_for_device(control_plane, {"inference"})
        with control_plane.client() as client, ThreadPoolExecutor(1) as pool:
            saved = client.post(f"/api/devices/{DEVICE}/snapshots", json={"name": "s"})
            assert saved.status_code == 201, saved.text
            restore = f"/api/snapshots/{saved.json()['id']}/restore"
            oracle_update = Model(
                running.document.model_copy(update={"model_version": 4, "oracle_updates": 9})
            )
            for adopted, expected_status in ((oracle_update, 409), (None, 200)):
                answer: Future[httpx.Response] = pool.submit(client.post, restore)
                ours = announced.expect(lambda a: a.model_version == 4, what="the restore")
                # Inference adopts the oracle's version 4 first (ignoring the restore's), or
                # (None) the restore's own.
                fingerprint = model_fingerprint(model_of(ours) if adopted is None else adopted)
                publish(
                    session, keys.acknowledgement(DEVICE),
                    Acknowledgement(device=DEVICE, service="inference",
                                    subject=AcknowledgedModel(model_version=4,
                                                              fingerprint=fingerprint),
                                    outcome="applied", text="model version 4 in force",
                                    wall_time_ns=1),
                    Delivery.ACKNOWLEDGEMENT,
                )  # fmt: skip
                assert answer.result(60.0).status_code == expected_status, answer.result().text
            refused = [a for a in client.get("/api/audit").json() if "restored" in a["action"]]
            assert len(refused) == 1  # only the confirmed restore is audited as done
    finally:
        presence.close()
        queryable.close()
