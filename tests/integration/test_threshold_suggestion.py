"""The thresholds a calibration suggests, end to end over the real services and the real HTTP
server: the control plane calibrates the cue-following simulated subject, keeps the
suggestion cross-validated on that calibration, serves it to readers, keeps it across a
restart, and a therapist applies it with the existing, audited PUT."""

from __future__ import annotations

from pathlib import Path

import pytest

from orthosis.algorithm.threshold_suggestion import SHARED_GRID
from tests.integration.conftest import StartService
from tests.integration.control_plane_harness import (
    DEVICE,
    MONITOR_TOKEN,
    ControlPlaneProcess,
    StartControlPlane,
)
from tests.integration.test_calibration import (
    CALIBRATION,
    DONE_TIMEOUT_S,
    start_cue_following_pipeline,
    wait_calibration,
    wait_for_gateway,
)

SUGGESTION = f"/api/devices/{DEVICE}/thresholds/suggestion"


@pytest.fixture
def control_plane(
    start_service: StartService, start_control_plane: StartControlPlane, model_path: Path
) -> ControlPlaneProcess:
    start_cue_following_pipeline(start_service, model_path)
    control_plane = start_control_plane()
    wait_for_gateway(control_plane)
    return control_plane


def test_a_calibration_suggests_thresholds_that_survive_a_restart_and_can_be_applied(
    control_plane: ControlPlaneProcess,
) -> None:
    with control_plane.client() as client, control_plane.client(None) as anonymous:
        missing = client.get(SUGGESTION)
        assert missing.status_code == 404
        assert "no calibration with a threshold suggestion" in missing.json()["detail"]
        unknown = client.get("/api/devices/nobody/thresholds/suggestion")
        assert unknown.status_code == 404
        assert "nobody" in unknown.json()["detail"]
        assert anonymous.get(SUGGESTION).status_code == 401

        started = client.post(CALIBRATION, json={"protocol": "practice"})
        assert started.status_code == 202, started.text
        done = wait_calibration(client, lambda s: s["state"] == "done", DONE_TIMEOUT_S)
        snapshot = client.get(f"/api/snapshots/{done['snapshot_id']}").json()
        deployed = [
            e
            for e in client.get("/api/audit", params={"device": DEVICE}).json()
            if e["action"] == "calibration_deployed"
        ]

    with control_plane.client(MONITOR_TOKEN) as monitor:  # readers may look
        answer = monitor.get(SUGGESTION)
    assert answer.status_code == 200, answer.text
    view = answer.json()
    how = view["how"]
    assert view["calibration_id"] == started.json()["calibration_id"]
    assert view["snapshot_id"] == done["snapshot_id"]
    assert view["thresholds"] == how["thresholds"]
    assert view["thresholds"]["relax"] == 0.5
    assert view["thresholds"]["open"] == view["thresholds"]["close"]
    assert view["thresholds"]["open"] in SHARED_GRID
    # Cross-validated on the very recording the deployed model was trained on.
    assert how["ticks"] == snapshot["model"]["training"]["ticks"]
    assert (how["method"], how["seed"]) == (snapshot["model"]["method"], 0)
    assert how["folds"][0]["start"] == 0
    assert how["folds"][-1]["stop"] == how["ticks"]
    assert all(fold["transitions"] >= 1 for fold in how["folds"])
    assert len(how["scores"]) == len(how["grid"])
    assert how["suggested_score"] == max(how["scores"])
    assert how["score_at_default"] == how["scores"][how["grid"].index(0.5)]
    assert deployed[-1]["after"]["threshold_suggestion"] == view["thresholds"]

    control_plane.restart()
    with control_plane.client() as client:
        kept = client.get(SUGGESTION)
        assert kept.status_code == 200, kept.text
        assert kept.json() == view
        # Applying stays the therapist's existing PUT, audited as before.
        applied = client.put(f"/api/devices/{DEVICE}/thresholds", json=view["thresholds"])
        assert applied.status_code == 200, applied.text
        config = client.get(f"/api/devices/{DEVICE}/config").json()
        assert config["thresholds"] == view["thresholds"]
        actions = [e["action"] for e in client.get("/api/audit", params={"device": DEVICE}).json()]
        assert actions[-1] == "set_thresholds"
