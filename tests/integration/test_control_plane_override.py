"""The therapists' override end to end: a real control plane and a real motor bridge on a
loopback router, the classifier driving from a 100 Hz stream of fresh intents. A therapist's
PUT opens the hand (a ``source="override"`` retract) and its release gives it back; refused
calls (no token, a monitor, a bad body, an unknown device) publish nothing; every accepted
call is audited; the device's button and the therapist's override hold the hand open
together; a control plane that stops releases what it held, and a restarted one counts on
and shows what it last published.
How long a PUT takes to become a motor command is printed, never asserted."""

from __future__ import annotations

import queue
import statistics
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import pytest
import zenoh

from orthosis.errors import InvalidInputError
from orthosis.intents import Intent, MotorCommand
from orthosis.wire import keys
from orthosis.wire.messages import MotorCommandMessage, Override, decode
from orthosis_services.bus.channel_pump import ChannelPump
from tests.integration.conftest import Collect, StartService
from tests.integration.control_plane_harness import (
    DEVICE,
    MONITOR_TOKEN,
    ControlPlaneProcess,
    StartControlPlane,
)
from tests.integration.motor_bridge_harness import EXTEND, RETRACT, Bridge, put, start_bridge
from tests.message_builders import intent_message

OVERRIDE_URL = f"/api/devices/{DEVICE}/override"
TIMED_PRESSES = 10  # press/release cycles whose latency is printed
WAIT_S = 10.0


class IntentFeed:
    """Fresh CLOSE intents at 100 Hz from a thread of the test, as inference would send them:
    the classifier says "extend", so an override's "retract" stands out."""

    def __init__(self, session: zenoh.Session) -> None:
        self._session = session
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="intent feed", daemon=True)
        self.seq = 0

    def __enter__(self) -> IntentFeed:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.seq += 1
            put(self._session, keys.intent(DEVICE), intent_message(self.seq, Intent.CLOSE))
            self._stop.wait(0.01)  # pacing a periodic stream, not synchronisation


@dataclass(frozen=True)
class Arrival:
    received_ns: int  # time.perf_counter_ns() when the test's subscriber got it
    message: MotorCommandMessage


class TimedCommands:
    """The bridge's motor commands, stamped on arrival in the pump thread (not when the test
    gets round to looking at them), so that a latency measured with them is the system's."""

    def __init__(self, session: zenoh.Session) -> None:
        self._arrivals: queue.Queue[Arrival] = queue.Queue()
        self._pump = ChannelPump(
            session.declare_subscriber(
                keys.motor_command(DEVICE), zenoh.handlers.FifoChannel(8192)
            ),
            self._on_sample,
            name="timed motor commands",
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        received_ns = time.perf_counter_ns()
        try:
            self._arrivals.put(
                Arrival(received_ns, decode(MotorCommandMessage, sample.payload.to_bytes()))
            )
        except InvalidInputError as error:  # the test fails on the missing command instead
            print(f"undecodable motor command: {error}")

    def first(
        self, source: str, command: MotorCommand, *, after_ns: int
    ) -> tuple[Arrival, list[Arrival]]:
        """The first command of ``source`` and ``command`` received after ``after_ns``, and
        every command received before it (since the last call)."""
        skipped: list[Arrival] = []
        deadline = time.monotonic() + WAIT_S
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                arrival = self._arrivals.get(timeout=remaining)
            except queue.Empty:
                break
            message = arrival.message
            if arrival.received_ns > after_ns and (message.source, message.command) == (
                source,
                command,
            ):
                return arrival, skipped
            skipped.append(arrival)
        recent = [(a.message.source, a.message.command.name) for a in skipped[-5:]]
        raise AssertionError(f"no {source} {command.name} within {WAIT_S} s; last: {recent}")

    def close(self) -> None:
        self._pump.close()


@pytest.fixture
def commands(session: zenoh.Session) -> Iterator[TimedCommands]:
    timed = TimedCommands(session)
    yield timed
    timed.close()


def start_bridge_and_control_plane(
    start_service: StartService, start_control_plane: StartControlPlane
) -> ControlPlaneProcess:
    start_bridge(start_service, [DEVICE])
    control_plane = start_control_plane("--device", DEVICE)
    deadline = time.monotonic() + 30.0
    with control_plane.client() as client:
        while not client.get(OVERRIDE_URL).json()["motor_bridge_online"]:
            assert time.monotonic() < deadline, "the control plane never saw the motor bridge"
            time.sleep(0.1)  # polling the HTTP API with a deadline, not synchronisation
    return control_plane


def put_override(client: httpx.Client, pressed: bool) -> tuple[dict[str, Any], int, int]:
    """PUT the override; its answer, and when the request started and was answered."""
    started_ns = time.perf_counter_ns()
    answer = client.put(OVERRIDE_URL, json={"pressed": pressed})
    answered_ns = time.perf_counter_ns()
    assert answer.status_code == 200, answer.text
    body: dict[str, Any] = answer.json()
    return body, started_ns, answered_ns


def test_a_therapists_override_opens_the_hand_and_its_release_gives_it_back(
    session: zenoh.Session,
    collect: Collect,
    start_service: StartService,
    start_control_plane: StartControlPlane,
    commands: TimedCommands,
) -> None:
    bridge = Bridge(collect, DEVICE)
    published = collect(keys.therapist_override(DEVICE), Override)
    control_plane = start_bridge_and_control_plane(start_service, start_control_plane)
    with IntentFeed(session), control_plane.client() as client:
        commands.first("classifier", EXTEND, after_ns=0)
        assert client.get(f"/api/devices/{DEVICE}").json()["therapist_override"] is False

        # Refused calls publish nothing: shown below by the first message and command after.
        with control_plane.client(token=None) as anonymous:
            missing = anonymous.put(OVERRIDE_URL, json={"pressed": True})
            assert missing.status_code == 401, missing.text
            assert missing.headers["www-authenticate"] == "Bearer"
        with control_plane.client(token=MONITOR_TOKEN) as monitor:
            refused = monitor.put(OVERRIDE_URL, json={"pressed": True})
            assert refused.status_code == 403, refused.text
            assert "therapist" in refused.json()["detail"]
            assert monitor.get(OVERRIDE_URL).status_code == 200  # a monitor may read it
        for body in ({"pressed": "yes"}, {"pressed": 1}, {}, {"pressed": True, "by": "x"}):
            bad = client.put(OVERRIDE_URL, json=body)
            assert bad.status_code == 422, (body, bad.text)
            named = {error["loc"][-1] for error in bad.json()["detail"]}
            assert named == ({"by"} if "by" in body else {"pressed"}), (body, bad.text)
        not_json = client.put(
            OVERRIDE_URL, content=b"pressed", headers={"Content-Type": "application/json"}
        )
        assert not_json.status_code == 422, not_json.text
        ghost = client.put("/api/devices/ghost/override", json={"pressed": True})
        assert ghost.status_code == 404, ghost.text

        # Pressed: the hand opens, whatever the classifier keeps saying.
        answer, started_ns, answered_ns = put_override(client, True)
        assert (answer["device"], answer["pressed"], answer["by"]) == (DEVICE, True, "alice")
        arrival, before = commands.first("override", RETRACT, after_ns=started_ns)
        print(
            f"\nPUT pressed -> retract command: {(arrival.received_ns - started_ns) / 1e6:.1f} ms"
            f" (HTTP answer after {(answered_ns - started_ns) / 1e6:.1f} ms)"
        )
        assert {a.message.source for a in before} <= {"classifier"}  # no refused call drove it
        first = published.expect(lambda m: True, what="the first therapist override")
        assert (first.seq, first.pressed) == (answer["seq"], True)  # none of the refused ones
        event = bridge.event("override_pressed", origin="therapist")
        assert event.details["pressed_by"] == ["therapist"]
        later, _ = commands.first("override", RETRACT, after_ns=arrival.received_ns)
        assert later.message.seq > arrival.message.seq  # the override wins over the intents
        assert client.get(f"/api/devices/{DEVICE}").json()["therapist_override"] is True
        view = client.get(OVERRIDE_URL).json()
        assert (view["pressed"], view["seq"], view["by"]) == (True, answer["seq"], "alice")

        # Released: extend until the next fresh intent, then the classifier again.
        released, started_ns, _ = put_override(client, False)
        assert released["seq"] > answer["seq"]
        extend, during = commands.first("override", EXTEND, after_ns=started_ns)
        assert all(a.message.command == RETRACT for a in during)
        commands.first("classifier", EXTEND, after_ns=extend.received_ns)
        bridge.event("override_released", origin="therapist")
        assert client.get(OVERRIDE_URL).json()["pressed"] is False

        # More presses, for the figure: request to command, and request to answer.
        to_command_ms, to_answer_ms = [], []
        for _ in range(TIMED_PRESSES):
            _, started_ns, answered_ns = put_override(client, True)
            arrival, _ = commands.first("override", RETRACT, after_ns=started_ns)
            to_command_ms.append((arrival.received_ns - started_ns) / 1e6)
            to_answer_ms.append((answered_ns - started_ns) / 1e6)
            _, started_ns, _ = put_override(client, False)
            extend, _ = commands.first("override", EXTEND, after_ns=started_ns)
            commands.first("classifier", EXTEND, after_ns=extend.received_ns)  # back in control
        print(
            f"{TIMED_PRESSES} presses: PUT -> retract command median "
            f"{statistics.median(to_command_ms):.1f} ms, max {max(to_command_ms):.1f} ms; "
            f"HTTP answer median {statistics.median(to_answer_ms):.1f} ms, "
            f"max {max(to_answer_ms):.1f} ms"
        )

        # Every accepted call, and only those, is in the audit log, in order.
        entries = client.get("/api/audit", params={"device": DEVICE}).json()
        audited = [e for e in entries if e["action"].startswith("override_")]
        assert len(audited) == 2 + 2 * TIMED_PRESSES
        assert all((e["who"], e["role"], e["device"]) == ("alice", "therapist", DEVICE)
                   for e in audited)  # fmt: skip
        assert [e["action"] for e in audited[:2]] == ["override_pressed", "override_released"]
        assert [e["before"] for e in audited[:2]] == [{"pressed": False}, {"pressed": True}]
        assert [e["after"]["pressed"] for e in audited] == [True, False] * (1 + TIMED_PRESSES)
        assert audited[0]["after"]["seq"] == answer["seq"]
        assert all(e["wall_time_ns"] > 0 for e in audited)
        seqs = [e["after"]["seq"] for e in audited]
        assert seqs == sorted(set(seqs))  # strictly increasing, as the bridge demands


def test_the_button_and_the_therapist_hold_the_hand_open_together(
    session: zenoh.Session,
    collect: Collect,
    start_service: StartService,
    start_control_plane: StartControlPlane,
    commands: TimedCommands,
) -> None:
    bridge = Bridge(collect, DEVICE)
    control_plane = start_bridge_and_control_plane(start_service, start_control_plane)
    with IntentFeed(session), control_plane.client() as client:
        commands.first("classifier", EXTEND, after_ns=0)
        button = Override(device=DEVICE, seq=1, pressed=True, wall_time_ns=time.time_ns())
        put(session, keys.override(DEVICE), button)
        commands.first("override", RETRACT, after_ns=0)
        bridge.event("override_pressed", origin="button")

        put_override(client, True)
        bridge.event("override_also_pressed", origin="therapist")
        put_override(client, False)
        still = bridge.event("override_still_pressed", origin="therapist")
        assert still.details["pressed_by"] == ["button"]
        # Still open: the commands of the next intents retract.
        checked = time.perf_counter_ns()
        for _ in range(5):
            arrival, skipped = commands.first("override", RETRACT, after_ns=checked)
            assert all(a.message.command == RETRACT for a in skipped)
            checked = arrival.received_ns

        started_ns = time.perf_counter_ns()
        put(session, keys.override(DEVICE), button.model_copy(update={"seq": 2, "pressed": False}))
        _, during = commands.first("override", EXTEND, after_ns=started_ns)
        assert all(a.message.command == RETRACT for a in during)  # none extended before
        bridge.event("override_released", origin="button")


def test_a_control_plane_that_stops_releases_the_override_it_held(
    session: zenoh.Session,
    collect: Collect,
    start_service: StartService,
    start_control_plane: StartControlPlane,
    commands: TimedCommands,
) -> None:
    bridge = Bridge(collect, DEVICE)
    published = collect(keys.therapist_override(DEVICE), Override)
    control_plane = start_bridge_and_control_plane(start_service, start_control_plane)
    with IntentFeed(session):
        commands.first("classifier", EXTEND, after_ns=0)
        with control_plane.client() as client:
            _, started_ns, _ = put_override(client, True)
        commands.first("override", RETRACT, after_ns=started_ns)
        stopping_ns = time.perf_counter_ns()
        assert control_plane.service.stop() == 0, control_plane.service.log()
        release = published.expect(lambda m: not m.pressed, what="the release at shutdown")
        assert release.device == DEVICE
        commands.first("override", EXTEND, after_ns=stopping_ns)
        bridge.event("override_released", origin="therapist")

        # Restarted on the same database, it counts on from the audit log: no gap, no repeat.
        control_plane.restart()
        with control_plane.client() as client:
            answer, started_ns, _ = put_override(client, True)
            assert answer["seq"] == release.seq + 1
            commands.first("override", RETRACT, after_ns=started_ns)  # the bridge took it
            entries = client.get("/api/audit", params={"device": DEVICE}).json()
        shutdown = [e for e in entries if e["who"] == "control_plane"]
        assert [(e["role"], e["action"], e["after"]["seq"]) for e in shutdown] == [
            ("service", "override_released", release.seq)
        ]

        # Killed while pressed, it cannot release; restarted, it shows the override pressed
        # (from the audit log), so that a therapist can let go of it.
        control_plane.service.kill()
        control_plane.restart()
        with control_plane.client() as client:
            view = client.get(OVERRIDE_URL).json()
            assert (view["pressed"], view["seq"], view["by"]) == (True, answer["seq"], "alice")
            assert client.get(f"/api/devices/{DEVICE}").json()["therapist_override"] is True
            released, started_ns, _ = put_override(client, False)
            assert released["seq"] == answer["seq"] + 1
            commands.first("override", EXTEND, after_ns=started_ns)
