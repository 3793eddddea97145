"""The control plane's database locked by another process, or on a read-only filesystem,
with the real pipeline and the control plane as real processes over real HTTP: a change is
refused within the busy timeout with a 503 naming the database and the cause, nothing reaches
the pipeline, reads and the therapists' override keep working (its audit entry waits in
order), and once the database is usable again the next change succeeds and is audited."""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from orthosis.intents import MotorCommand
from orthosis.wire import keys
from orthosis.wire.messages import Event, IntentMessage, MotorCommandMessage
from orthosis_services.control_plane.store import BUSY_TIMEOUT_S
from tests.integration.conftest import Collect, StartService
from tests.integration.control_plane_harness import DEVICE, StartControlPlane, start_pipeline
from tests.integration.test_control_plane_config import config_applied, wait_for_device
from tests.integration.tmpfs import mount, mounted_tmpfs

THRESHOLDS_URL = f"/api/devices/{DEVICE}/thresholds"
OVERRIDE_URL = f"/api/devices/{DEVICE}/override"
CHANGED = {"relax": 0.61, "open": 0.72, "close": 0.83}
AGAIN = {"relax": 0.62, "open": 0.73, "close": 0.84}
# A refusal comes after the busy timeout, plus an HTTP round trip on two busy cores.
REFUSAL_BOUND_S = BUSY_TIMEOUT_S + 3.0


@pytest.fixture
def database_disk(tmp_path: Path) -> Iterator[Path]:
    """A tmpfs for the database, which the test remounts read-only (root only); unmounted
    at the end (request it before the service fixtures, so that they stop first)."""
    with mounted_tmpfs(
        tmp_path / "database-disk", "16m", why="a database disk that goes read-only"
    ) as disk:
        yield disk


def audit_actions(client: httpx.Client) -> list[tuple[str, object]]:
    answer = client.get("/api/audit", params={"device": DEVICE})
    assert answer.status_code == 200, answer.text
    return [(row["action"], row["after"]) for row in answer.json()]


def timed_put(client: httpx.Client, url: str, body: object) -> tuple[httpx.Response, float]:
    started = time.monotonic()
    answer = client.put(url, json=body)
    return answer, time.monotonic() - started


def test_a_locked_database_refuses_changes_in_bounded_time_and_never_the_override(
    start_service: StartService,
    start_control_plane: StartControlPlane,
    model_path: Path,
    collect: Collect,
    tmp_path: Path,
) -> None:
    events = collect(keys.events(DEVICE), Event)
    intents = collect(keys.intent(DEVICE), IntentMessage)
    motor = collect(keys.motor_command(DEVICE), MotorCommandMessage)
    start_pipeline(start_service, model_path)
    database = tmp_path / "locked.sqlite3"
    control_plane = start_control_plane("--device", DEVICE, database=database)
    wait_for_device(control_plane, {"inference", "oracle", "gateway", "motor_bridge"})
    holder = sqlite3.connect(database, isolation_level=None)
    with control_plane.client() as client:
        holder.execute("BEGIN EXCLUSIVE")  # another process's long transaction
        try:
            answer, took_s = timed_put(client, THRESHOLDS_URL, CHANGED)
            assert answer.status_code == 503, answer.text
            detail = answer.json()["detail"]
            assert "locked" in detail, detail
            assert str(database) in detail, detail
            assert took_s < REFUSAL_BOUND_S, f"the refusal took {took_s:.1f} s"
            snapshot = client.post(f"/api/devices/{DEVICE}/snapshots", json={"name": "s"})
            assert snapshot.status_code == 503, snapshot.text
            # Reads still work (WAL: readers do not wait for a writer), the pipeline runs on
            # the config it had, and the override does not wait for the database at all.
            config = client.get(f"/api/devices/{DEVICE}/config")
            assert config.status_code == 200, config.text
            assert config.json()["config_version"] == 0
            motor.drain()
            intents.expect(lambda m: m.config_version == 0, what="intents on config 0")
            pressed, press_s = timed_put(client, OVERRIDE_URL, {"pressed": True})
            assert pressed.status_code == 200, pressed.text
            assert press_s < 1.0, f"the override waited {press_s:.2f} s for the database"
            motor.expect(
                lambda m: m.source == "override" and m.command == MotorCommand.RETRACT_TENDON,
                what="the override opening the hand while the database is locked",
            )
            released, release_s = timed_put(client, OVERRIDE_URL, {"pressed": False})
            assert released.status_code == 200, released.text
            assert release_s < 1.0, f"the release waited {release_s:.2f} s for the database"
            motor.expect(lambda m: m.source != "override", what="the classifier back in charge")
        finally:
            holder.execute("ROLLBACK")
            holder.close()
        freed = time.monotonic()
        answer = client.put(THRESHOLDS_URL, json=CHANGED)
        recovery_s = time.monotonic() - freed
        assert answer.status_code == 200, answer.text
        assert answer.json()["config_version"] == 1
        events.expect(config_applied(1), what="inference's config_applied 1")
        actions = audit_actions(client)
    # Every accepted change is audited, in order; the refused ones are not.
    assert [a for a, _ in actions] == ["override_pressed", "override_released", "set_thresholds"]
    log = control_plane.service.log()
    assert "database refusal(s) since the control plane started" in log, log
    print(
        f"locked: change refused after {took_s:.2f} s (503), override pressed in "
        f"{press_s:.3f} s and released in {release_s:.3f} s with its audit kept in memory; "
        f"first change after the release applied in {recovery_s:.2f} s"
    )


def test_a_read_only_database_is_read_and_written_again_once_writable(
    database_disk: Path,
    start_service: StartService,
    start_control_plane: StartControlPlane,
    model_path: Path,
    collect: Collect,
) -> None:
    events = collect(keys.events(DEVICE), Event)
    motor = collect(keys.motor_command(DEVICE), MotorCommandMessage)
    start_pipeline(start_service, model_path)
    database = database_disk / "control-plane.sqlite3"
    control_plane = start_control_plane("--device", DEVICE, database=database)
    wait_for_device(control_plane, {"inference", "oracle", "gateway", "motor_bridge"})
    with control_plane.client() as client:
        assert client.put(THRESHOLDS_URL, json=CHANGED).status_code == 200
    # SQLite keeps the file open for writing, which no remount can take away; so the
    # control plane stops, the filesystem goes read-only, and it starts on it.
    assert control_plane.service.stop() == 0, control_plane.service.log()
    if mount(["-o", "remount,ro", str(database_disk)]).returncode != 0:
        pytest.fail("could not remount the database's tmpfs read-only")
    control_plane.restart()
    with control_plane.client() as client:
        config = client.get(f"/api/devices/{DEVICE}/config")
        assert config.status_code == 200, config.text
        assert config.json()["thresholds"] == CHANGED  # read from the read-only file
        answer, took_s = timed_put(client, THRESHOLDS_URL, AGAIN)
        assert answer.status_code == 503, answer.text
        detail = answer.json()["detail"]
        assert "read-only" in detail, detail
        assert str(database) in detail, detail
        assert took_s < REFUSAL_BOUND_S
        assert client.get(f"/api/devices/{DEVICE}/config").json()["config_version"] == 1
        pressed = client.put(OVERRIDE_URL, json={"pressed": True})
        assert pressed.status_code == 200, pressed.text
        motor.drain()
        motor.expect(
            lambda m: m.source == "override" and m.command == MotorCommand.RETRACT_TENDON,
            what="the override opening the hand on a read-only database",
        )
        assert client.put(OVERRIDE_URL, json={"pressed": False}).status_code == 200
        assert control_plane.service.process.poll() is None
        assert mount(["-o", "remount,rw", str(database_disk)]).returncode == 0
        writable = time.monotonic()
        answer = client.put(THRESHOLDS_URL, json=AGAIN)
        recovery_s = time.monotonic() - writable
        assert answer.status_code == 200, answer.text
        assert answer.json()["config_version"] == 2
        events.expect(config_applied(2), what="inference's config_applied 2")
        actions = [a for a, _ in audit_actions(client)]
    assert actions == ["set_thresholds", "override_pressed", "override_released", "set_thresholds"]
    log = control_plane.service.log()
    assert "read-only filesystem" in log, log
    assert "writable again" in log, log
    print(
        f"read-only: change refused in {took_s:.2f} s (503); reads and the override worked; "
        f"first change once writable applied in {recovery_s:.2f} s"
    )
