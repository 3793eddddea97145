"""The control plane's config API against the real services: a threshold change is answered
with the version inference reports; bad bodies, unknown devices and bad tokens get clear 4xx;
two therapists writing at once are both applied in order and audited truthfully; config
survives a control-plane restart and reaches a late-started inference."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx

from orthosis.wire import keys
from orthosis.wire.messages import Event, IntentMessage
from tests.integration.conftest import Collect, StartService
from tests.integration.control_plane_harness import (
    DEVICE,
    MONITOR_TOKEN,
    OTHER_THERAPIST_TOKEN,
    THERAPIST_TOKEN,
    ControlPlaneProcess,
    StartControlPlane,
    start_pipeline,
)

CHANGED = {"relax": 0.61, "open": 0.72, "close": 0.83}


def wait_for_device(control_plane: ControlPlaneProcess, services: set[str]) -> None:
    """Until the control plane lists ``DEVICE`` with ``services`` present."""
    deadline = time.monotonic() + 30.0
    with control_plane.client() as client:
        while True:
            answer = client.get(f"/api/devices/{DEVICE}")
            if answer.status_code == 200 and services <= set(answer.json()["services"]):
                return
            assert time.monotonic() < deadline, f"device never seen: {answer.text}"
            time.sleep(0.1)  # polling the HTTP API with a deadline, not synchronisation


def config_applied(version: int) -> Callable[[Event], bool]:
    return lambda event: (
        event.service == "inference"
        and event.kind == "config_applied"
        and event.details.get("config_version") == version
    )


def test_a_threshold_change_is_answered_with_the_version_inference_applied(
    start_service: StartService,
    start_control_plane: StartControlPlane,
    model_path: Path,
    collect: Collect,
) -> None:
    events = collect(keys.events(DEVICE), Event)
    intents = collect(keys.intent(DEVICE), IntentMessage)
    start_pipeline(start_service, model_path)
    control_plane = start_control_plane()
    wait_for_device(control_plane, {"inference", "oracle", "gateway"})
    with control_plane.client() as client:
        before = client.get(f"/api/devices/{DEVICE}/config").json()
        assert before["config_version"] == 0
        assert before["oracle"]["pool_size"] == 20  # the model's own settings

        answer = client.put(f"/api/devices/{DEVICE}/thresholds", json=CHANGED)
        assert answer.status_code == 200, answer.text
        assert answer.json() == {"config_version": 1, "applied_version": 1}
        # Inference said so on the bus, and its intents carry the version from then on.
        applied = events.expect(config_applied(1), what="inference's config_applied 1")
        assert applied.details["thresholds"] == CHANGED
        intents.expect(lambda m: m.config_version == 1, what="an intent of config version 1")

        now = client.get(f"/api/devices/{DEVICE}/config").json()
        assert now["config_version"] == 1
        assert now["applied_version"] == 1
        assert now["thresholds"] == CHANGED
        status = client.get(f"/api/devices/{DEVICE}").json()
        assert status["online"] is True
        assert status["intent"] in ("relax", "open", "close")
        assert status["rates_hz"]["intent"] > 0

        # Advanced: the oracle settings the same way; the thresholds stay as they were.
        oracle = {**before["oracle"], "pool_size": 30, "correction_entropy": 0.5}
        answer = client.put(f"/api/devices/{DEVICE}/oracle", json=oracle)
        assert answer.status_code == 200, answer.text
        assert answer.json() == {"config_version": 2, "applied_version": 2}
        applied = events.expect(config_applied(2), what="inference's config_applied 2")
        assert applied.details["oracle"] == oracle
        assert applied.details["thresholds"] == CHANGED

        def oracle_applied(event: Event) -> bool:
            return (
                event.service == "oracle"
                and event.kind == "config_applied"
                and (event.details.get("config_version") == 2)
            )

        # The oracle may have said so before inference did: look at what was seen, then wait.
        if not any(oracle_applied(event) for event in events.seen):
            events.expect(oracle_applied, what="the oracle's config_applied 2")

        first, second = client.get("/api/audit", params={"device": DEVICE}).json()
        assert first["who"] == "alice"
        assert first["role"] == "therapist"
        assert first["action"] == "set_thresholds"
        assert first["before"]["config_version"] == 0
        assert first["after"] == {"config_version": 1, "thresholds": CHANGED}
        assert second["action"] == "set_oracle"
        assert second["before"] == {"config_version": 1, "oracle": before["oracle"]}
        assert second["after"] == {"config_version": 2, "oracle": oracle}


def test_bad_bodies_unknown_devices_and_bad_tokens_get_clear_4xx(
    start_control_plane: StartControlPlane,
) -> None:
    # The device is known from the settings; no inference runs, so a valid change times out.
    control_plane = start_control_plane("--device", DEVICE, "--ack-timeout-s", "1")
    url = f"/api/devices/{DEVICE}/thresholds"
    with control_plane.client() as client:
        too_high = client.put(url, json={**CHANGED, "relax": 1.5})
        assert too_high.status_code == 422
        [error] = too_high.json()["detail"]
        assert error["loc"] == ["body", "relax"]
        assert "less than or equal to 1" in error["msg"]

        wrong_type = client.put(url, json={**CHANGED, "open": "wide"})
        assert wrong_type.status_code == 422
        assert wrong_type.json()["detail"][0]["loc"] == ["body", "open"]
        unknown_field = client.put(url, json={**CHANGED, "grip": 0.5})
        assert unknown_field.status_code == 422
        assert unknown_field.json()["detail"][0]["loc"] == ["body", "grip"]
        assert client.put(url, content=b"{not json").status_code == 422
        oracle = client.put(
            f"/api/devices/{DEVICE}/oracle",
            json={"confident_entropy": 0.9, "unconfident_entropy": 0.1,
                  "correction_entropy": 0.6, "pool_size": 200},
        )  # fmt: skip
        assert oracle.status_code == 422
        assert "confident_entropy" in oracle.text

        unknown = client.put("/api/devices/nobody/thresholds", json=CHANGED)
        assert unknown.status_code == 404
        assert "nobody" in unknown.json()["detail"]
        assert client.get("/api/devices/nobody").status_code == 404

        timed_out = client.put(url, json=CHANGED)
        assert timed_out.status_code == 504
        assert "did not confirm config version 1" in timed_out.json()["detail"]

    with control_plane.client(token=None) as anonymous:
        missing = anonymous.get("/api/devices")
        assert missing.status_code == 401
        assert missing.headers["www-authenticate"] == "Bearer"
        assert anonymous.put(url, json=CHANGED).status_code == 401
    with control_plane.client("not-a-known-token-at-all") as stranger:
        assert stranger.get("/api/devices").status_code == 401
    with control_plane.client(MONITOR_TOKEN) as monitor:
        assert monitor.get(f"/api/devices/{DEVICE}/config").status_code == 200
        refused = monitor.put(url, json=CHANGED)
        assert refused.status_code == 403
        assert "monitor 'screen' may only read" in refused.json()["detail"]
        # Nothing a monitor tried was stored; the timed-out therapist change was, and the
        # audit log says it was never confirmed.
        audit = monitor.get("/api/audit").json()
        assert [(e["who"], e["action"]) for e in audit] == [
            ("alice", "set_thresholds"), ("alice", "config_unconfirmed"),
        ]  # fmt: skip
        assert "did not confirm config version 1" in audit[1]["after"]["reason"]


def test_two_therapists_writing_at_once_are_both_applied_in_order_and_audited(
    start_service: StartService,
    start_control_plane: StartControlPlane,
    model_path: Path,
    collect: Collect,
) -> None:
    events = collect(keys.events(DEVICE), Event)
    start_pipeline(start_service, model_path)
    control_plane = start_control_plane()
    wait_for_device(control_plane, {"inference"})
    bodies = {
        THERAPIST_TOKEN: {"relax": 0.55, "open": 0.65, "close": 0.75},
        OTHER_THERAPIST_TOKEN: {"relax": 0.45, "open": 0.35, "close": 0.25},
    }
    answers: dict[str, httpx.Response] = {}
    start = threading.Barrier(len(bodies))

    def write(token: str) -> None:
        with control_plane.client(token) as client:
            start.wait()
            answers[token] = client.put(f"/api/devices/{DEVICE}/thresholds", json=bodies[token])

    writers = [threading.Thread(target=write, args=(token,)) for token in bodies]
    for writer in writers:
        writer.start()
    for writer in writers:
        writer.join(120.0)
    assert all(answer.status_code == 200 for answer in answers.values()), answers
    versions = sorted(answer.json()["config_version"] for answer in answers.values())
    assert versions == [1, 2]
    for version in versions:
        events.expect(config_applied(version), what=f"config_applied {version}")

    with control_plane.client(MONITOR_TOKEN) as monitor:
        audit = monitor.get("/api/audit", params={"device": DEVICE}).json()
        final = monitor.get(f"/api/devices/{DEVICE}/config").json()
    assert [entry["after"]["config_version"] for entry in audit] == [1, 2]
    assert {entry["who"] for entry in audit} == {"alice", "bob"}
    first, second = audit
    # The second writer's "before" is exactly what the first wrote: nothing lost.
    assert second["before"] == first["after"]
    last_writer = THERAPIST_TOKEN if second["who"] == "alice" else OTHER_THERAPIST_TOKEN
    assert final["thresholds"] == bodies[last_writer]
    assert final["config_version"] == 2
    assert final["applied_version"] == 2


def test_config_survives_a_restart_and_reaches_a_late_inference(
    start_service: StartService,
    start_control_plane: StartControlPlane,
    model_path: Path,
    collect: Collect,
) -> None:
    events = collect(keys.events(DEVICE), Event)
    services = start_pipeline(start_service, model_path, with_gateway=False)
    control_plane = start_control_plane()
    wait_for_device(control_plane, {"inference"})
    with control_plane.client() as client:
        answer = client.put(f"/api/devices/{DEVICE}/thresholds", json=CHANGED)
        assert answer.status_code == 200, answer.text
    events.expect(config_applied(1), what="config_applied 1")

    control_plane.restart()  # same database file
    with control_plane.client(MONITOR_TOKEN) as monitor:
        config = monitor.get(f"/api/devices/{DEVICE}/config").json()
    assert config["config_version"] == 1
    assert config["thresholds"] == CHANGED

    # Inference restarts after the control plane: it asks the config queryable at start-up.
    services["inference"].kill()
    services["inference"].restart()
    applied = events.expect(config_applied(1), what="the restarted inference's config_applied")
    assert applied.details["thresholds"] == CHANGED
    services["oracle"].kill()
    services["oracle"].restart()
    events.expect(
        lambda e: e.service == "oracle" and e.kind == "config_applied"
        and e.details.get("config_version") == 1,
        what="the restarted oracle's config_applied",
    )  # fmt: skip
    with control_plane.client() as client:
        again = client.put(f"/api/devices/{DEVICE}/thresholds", json={**CHANGED, "open": 0.5})
        assert again.status_code == 200, again.text
        assert again.json()["config_version"] == 2


def test_a_placeholder_secret_is_refused_outside_development(
    tmp_path: Path, router_endpoint: str
) -> None:
    weak = tmp_path / "tokens.txt"
    weak.write_text("therapist alice changeme\n")
    command = [
        sys.executable, "-m", "orthosis_services.control_plane", "--connect", router_endpoint,
        "--tokens-file", str(weak), "--database", str(tmp_path / "db.sqlite3"),
    ]  # fmt: skip
    refused = subprocess.run(command, capture_output=True, text=True, timeout=60, check=False)
    assert refused.returncode == 2
    assert "refusing to start" in refused.stderr
    assert "therapist 'alice'" in refused.stderr
    without_tokens = [*command[:-4], "--database", str(tmp_path / "db.sqlite3")]
    nothing = subprocess.run(
        without_tokens,
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert nothing.returncode == 2
    assert "no tokens configured" in nothing.stderr


def test_development_mode_accepts_the_placeholder(
    start_control_plane: StartControlPlane, tmp_path: Path
) -> None:
    control_plane = start_control_plane("--development")
    with control_plane.client() as client:
        assert client.get("/api/devices").status_code == 200


def test_an_oversized_body_is_refused_before_it_is_read(
    start_control_plane: StartControlPlane,
) -> None:
    control_plane = start_control_plane("--device", DEVICE, "--ack-timeout-s", "1")
    url = f"/api/devices/{DEVICE}/thresholds"
    sent = 0

    def fifty_megabytes() -> Iterator[bytes]:
        nonlocal sent
        for _ in range(50):
            sent += 1
            yield b" " * 1_000_000

    with control_plane.client() as client:
        # Declared: refused on the header alone, after at most a little of the body is read.
        declared = client.put(
            url, content=fifty_megabytes(), headers={"content-length": "50000000"}
        )
        assert declared.status_code == 413
        assert "1048576 bytes" in declared.json()["detail"]
        assert sent < 50  # the client was stopped long before the 50 MB were out
        # Chunked, with no length: refused once the limit is passed.
        sent = 0
        chunked = client.put(url, content=fifty_megabytes())
        assert chunked.status_code == 413
        assert "more than 1048576 bytes" in chunked.json()["detail"]
        # A body within the limit still reaches validation, and the server is still there.
        assert client.put(url, json={**CHANGED, "relax": 1.5}).status_code == 422
        assert client.get("/api/health").status_code == 200
