"""The bus of ``orthosis up`` is closed by default: nobody connects without the credentials it
generates, a monitor's credentials only read, and the therapist's token stays the way to
change what the pipeline does. One real launcher, every service, the simulated subject."""

from __future__ import annotations

import json
import socket
import stat
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import zenoh

from orthosis.intents import MotorCommand
from orthosis.wire import keys
from orthosis.wire.messages import (
    Event,
    FeatureVector,
    IntentMessage,
    MotorCommandMessage,
)
from orthosis_services.launcher.bus_access import MONITOR_USER
from orthosis_services.launcher.service_plan import SERVICES
from tests.integration.conftest import Collector, client_config, free_port
from tests.integration.launcher_harness import Launcher, monitor_config, start_launcher
from tests.message_builders import forged_writes

DEVICE = "sim1"
# Long enough for the motor bridge to act on an override (it does at once, within a tick).
WATCH_S = 1.5


class Running:
    def __init__(self, launcher: Launcher, banner: str, control_port: int) -> None:
        self.launcher = launcher
        self.banner = banner
        self.control_url = f"http://127.0.0.1:{control_port}/api"
        token = banner.split("#token=", 1)[1].split(maxsplit=1)[0]
        self.headers = {"Authorization": f"Bearer {token}"}

    @property
    def state(self) -> Path:
        return self.launcher.state_dir

    def monitor(self) -> zenoh.Session:
        return zenoh.open(monitor_config(self.launcher))

    def client(self, **usrpwd: str) -> zenoh.Config:
        """A client config of the launcher's router with the given user/password, if any."""
        config = client_config(self.launcher.endpoint)
        if usrpwd:
            config.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
        return config


@pytest.fixture(scope="module")
def running(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Running]:
    control_port = free_port()
    launcher = start_launcher(
        tmp_path_factory.mktemp("secure-bus") / "run",
        f"tcp/127.0.0.1:{free_port()}",
        "--source", "simulated", "--control-plane-port", str(control_port),
    )  # fmt: skip
    try:
        yield Running(launcher, launcher.wait_up(), control_port)
    finally:
        assert launcher.stop() == 0, launcher.output()


def test_credentials_are_written_for_this_user_only(running: Running) -> None:
    directory = running.state / "zenoh"
    assert stat.S_IMODE(directory.stat().st_mode) == 0o700
    files = sorted(directory.iterdir())
    expected = {f"{name}.json5" for name in SERVICES if name != "device_emulator"}
    assert expected | {"users", "pipeline-users"} == {path.name for path in files}
    monitor = running.state / "zenoh-monitor.json5"
    for path in [*files, monitor]:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    router_users = {line.split(":")[0] for line in (directory / "users").read_text().split()}
    pipeline_users = {
        line.split(":")[0] for line in (directory / "pipeline-users").read_text().split()
    }
    assert MONITOR_USER in router_users
    assert MONITOR_USER not in pipeline_users  # a monitor cannot link to a service directly
    assert router_users - {MONITOR_USER} == pipeline_users
    # The banner gives the monitor's config and a subscriber that uses it.
    assert f"monitor     {monitor}" in running.banner
    assert f'zenoh.Config.from_file("{monitor}")' in running.banner


def test_nobody_connects_without_the_right_credentials(running: Running) -> None:
    password_of = dict(
        line.split(":", 1) for line in (running.state / "zenoh" / "users").read_text().split()
    )
    refused = {
        "no credentials": running.client(),
        "a wrong password": running.client(user=MONITOR_USER, password="guess"),
        "a service's name with the monitor's password": running.client(
            user="inference", password=password_of[MONITOR_USER]
        ),
        "an unknown user": running.client(user="intruder", password=password_of["inference"]),
    }
    connected = [what for what, config in refused.items() if connects(config)]
    assert connected == [], f"clients connected with {connected}"
    # The right ones do: the refusals above are about the credentials, not the endpoint.
    assert connects(running.client(user="inference", password=password_of["inference"]))


def connects(config: zenoh.Config) -> bool:
    try:
        with zenoh.open(config):
            return True
    except zenoh.ZError:
        return False


def test_a_monitor_sees_every_stage(running: Running) -> None:
    with running.monitor() as session:
        stages: dict[str, Collector[Any]] = {
            "features": Collector(session, keys.features(DEVICE), FeatureVector),
            "intent": Collector(session, keys.intent(DEVICE), IntentMessage),
            "command": Collector(session, keys.motor_command(DEVICE), MotorCommandMessage),
        }
        for name, collector in stages.items():
            assert_100_hz(collector, name)
            collector.close()


def assert_100_hz(collector: Collector[Any], name: str) -> None:
    """100 consecutive ticks of sensor time, 95 % of them seen (a monitor's DROP delivery)."""
    first = collector.expect(lambda _m: True, what=f"{name} flowing", timeout_s=30)
    last = collector.expect(lambda m: m.seq >= first.seq + 100, what=name, timeout_s=10)
    seen = {m.seq for m in collector.seen if first.seq <= m.seq <= last.seq}
    assert len(seen) >= 0.95 * (last.seq - first.seq + 1), (name, len(seen))


def test_a_monitor_writes_nothing_that_any_service_acts_on(running: Running) -> None:
    config_before = httpx.get(
        f"{running.control_url}/devices/{DEVICE}/config", headers=running.headers, timeout=10
    ).json()
    with running.monitor() as writer, running.monitor() as witness:
        # What a second reader receives is what the router let through.
        seen: list[tuple[str, bytes]] = []
        subscribers = [
            witness.declare_subscriber(
                key_expr,
                lambda sample: seen.append((str(sample.key_expr), sample.payload.to_bytes())),
            )
            for key_expr in (keys.everything(DEVICE), keys.batches("intent"))
        ]
        commands = Collector(witness, keys.motor_command(DEVICE), MotorCommandMessage)
        commands.expect(lambda m: m.source == "classifier", what="a classifier command")
        forged = forged_writes(DEVICE)
        token = writer.liveliness().declare_token(keys.alive(DEVICE, "forged"))
        deadline = time.monotonic() + WATCH_S
        while time.monotonic() < deadline:  # held, like the override that was obeyed
            for key, payload in forged.items():
                writer.put(key, payload)
            time.sleep(0.01)
        commands.drain()
        token.undeclare()  # type: ignore[no-untyped-call]
        for subscriber in subscribers:
            subscriber.undeclare()  # type: ignore[no-untyped-call]
        let_through = [key for key, payload in seen if forged.get(key) == payload]
        assert seen, "the witness saw nothing at all"
        assert let_through == [], f"forged messages reached a reader: {sorted(set(let_through))}"
        assert {m.source for m in commands.seen} == {"classifier"}
        answer = httpx.get(
            f"{running.control_url}/devices/{DEVICE}", headers=running.headers, timeout=10
        ).json()
        assert "forged" not in answer["services"]
        config_after = httpx.get(
            f"{running.control_url}/devices/{DEVICE}/config", headers=running.headers, timeout=10
        ).json()
        assert config_after == config_before

        # The therapist's override through the control plane is obeyed: the observation
        # above could see an override, had one reached the motor bridge.
        url = f"{running.control_url}/devices/{DEVICE}/override"
        pressed = httpx.put(url, json={"pressed": True}, headers=running.headers, timeout=10)
        assert pressed.status_code == 200, pressed.text
        try:
            obeyed = commands.expect(lambda m: m.source == "override", what="the override")
            assert obeyed.command == MotorCommand.RETRACT_TENDON
        finally:
            httpx.put(url, json={"pressed": False}, headers=running.headers, timeout=10)
        commands.expect(lambda m: m.source == "classifier", what="the classifier back")
        commands.close()


def test_a_flood_of_connection_attempts_changes_nothing(running: Running) -> None:
    host, port = running.launcher.endpoint.removeprefix("tcp/").rsplit(":", 1)

    def garbage(count: int) -> None:
        for index in range(count):
            with socket.create_connection((host, int(port)), timeout=5) as connection:
                connection.sendall(bytes([index % 256]) * 512)

    floods = [threading.Thread(target=garbage, args=(200,)) for _ in range(2)]
    for flood in floods:
        flood.start()
    # And Zenoh clients that speak the protocol, with no credentials.
    assert not any(connects(running.client()) for _ in range(50))
    for flood in floods:
        flood.join()
    with running.monitor() as session:
        events = Collector(session, keys.events(DEVICE), Event)
        intents = Collector(session, keys.intent(DEVICE), IntentMessage)
        first = intents.expect(lambda _m: True, what="intents after the flood", timeout_s=10)
        intents.expect(lambda m: m.seq >= first.seq + 100, what="100 ticks more")
        assert all(e.kind != "service_exited" for e in events.drain()), events.seen
        intents.close()
        events.close()
    assert running.launcher.process.poll() is None
