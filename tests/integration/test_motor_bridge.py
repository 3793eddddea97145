"""The motor bridge as a real process over a real Zenoh router: commands follow intents, bad
input never moves the motor, the override wins, the watchdog holds, devices never mix, an
intent that overtakes its model's announcement waits for it, and the bridge asks every model
queryable for the versions they run."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Callable

import pytest
import zenoh

from orthosis.intents import Intent
from orthosis.wire import keys
from orthosis.wire.messages import Override, encode
from tests.integration.conftest import (
    Collect,
    StartService,
    client_config,
    free_port,
)
from tests.integration.motor_bridge_harness import (
    EXTEND,
    RETRACT,
    Bridge,
    ModelServer,
    model_announcement,
    put,
    start_bridge,
)
from tests.message_builders import feature_tick, intent_message

MS = 1_000_000


def test_commands_follow_intents(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    bridge = Bridge(collect, "d1")
    start_bridge(start_service, ["d1"])
    expected = [(Intent.RELAX, EXTEND), (Intent.OPEN, RETRACT), (Intent.RELAX, RETRACT)]
    expected += [(Intent.CLOSE, EXTEND), (Intent.OPEN, RETRACT)]
    for seq, (value, command) in enumerate(expected, start=1):
        put(session, keys.intent("d1"), intent_message(seq, value))
        message = bridge.command_for(seq)
        assert message.command == command
        assert message.sensor_time_ns == seq * 10 * MS
        assert message.model_version == 1
    # The simulated tendon retracts: the state shows it moving, released from the start hold.
    state = bridge.states.expect(lambda s: s.position_counts > 500, what="a retracting motor")
    assert state.command == RETRACT
    assert not state.holding
    assert state.sensor_time_ns == 50 * MS


def _with(payload: bytes, old: bytes, new: bytes) -> bytes:
    assert old in payload
    return payload.replace(old, new)


def test_bad_intents_are_rejected_reported_and_never_move_the_motor(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    bridge = Bridge(collect, "d1")
    start_bridge(start_service, ["d1"])

    # Every bad intent says OPEN: had one been applied, the RELAX after it would retract.
    def edited(old: bytes, new: bytes) -> Callable[[int], bytes]:
        return lambda seq: _with(encode(intent_message(seq, Intent.OPEN)), old, new)

    bad_payloads: list[tuple[str, Callable[[int], bytes]]] = [
        ("not_json", lambda seq: b"{not json"),
        ("non_finite", edited(b"0.8", b"NaN")),
        ("wrong_length", edited(b"[0.1,0.8,0.1]", b"[0.1,0.8]")),
        ("missing_field", edited(b'"intent":1,', b"")),
        ("unknown_field", edited(b'"intent":1,', b'"intent":1,"x":3,')),
        ("wrong_schema_version", edited(b'"schema_version":1', b'"schema_version":9')),
        ("unknown_device", lambda seq: encode(intent_message(seq, Intent.OPEN, device="ghost"))),
        (
            "unknown_model_version",
            lambda seq: encode(intent_message(seq, Intent.OPEN, model_version=7)),
        ),
    ]
    for case, (reason, make_payload) in enumerate(bad_payloads):
        bad_seq, marker_seq = 2 * case + 1, 2 * case + 2
        put(session, keys.intent("d1"), make_payload(bad_seq))
        event = bridge.event("rejected", reason=reason, topic="intent")
        assert event.severity == "warning"
        assert event.details["count"] == 1
        put(session, keys.intent("d1"), intent_message(marker_seq, Intent.RELAX))
        assert bridge.command_for(marker_seq).command == EXTEND, reason
    assert all(m.command == EXTEND for m in bridge.commands.seen)
    state = bridge.states.expect(lambda s: not s.holding, what="a released motor")
    assert state.position_counts == pytest.approx(0.0, abs=1.0)


def test_duplicated_and_out_of_order_seq_are_rejected(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    bridge = Bridge(collect, "d1")
    start_bridge(start_service, ["d1"])
    put(session, keys.intent("d1"), intent_message(10, Intent.OPEN))
    assert bridge.command_for(10).command == RETRACT
    put(session, keys.intent("d1"), intent_message(10, Intent.CLOSE))
    bridge.event("rejected", reason="duplicate_seq")
    put(session, keys.intent("d1"), intent_message(9, Intent.CLOSE))
    bridge.event("rejected", reason="out_of_order_seq")
    put(session, keys.intent("d1"), intent_message(11, Intent.RELAX))
    # Relax repeats "retract": neither CLOSE was applied.
    assert bridge.command_for(11).command == RETRACT
    assert [m.seq for m in bridge.commands.seen] == [10, 11]


def test_a_restarted_intent_source_is_followed(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    bridge = Bridge(collect, "d1")
    start_bridge(start_service, ["d1"])
    put(session, keys.intent("d1"), intent_message(1000, Intent.OPEN))
    bridge.command_for(1000)
    for seq in range(5):  # the inference restarted and counts from 0 again
        put(session, keys.intent("d1"), intent_message(seq, Intent.CLOSE, sensor_time_ns=seq))
    assert bridge.command_for(4).command == EXTEND


def test_override_wins_and_release_returns_to_the_classifier(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    bridge = Bridge(collect, "d1")
    start_bridge(start_service, ["d1"])
    put(session, keys.intent("d1"), intent_message(1, Intent.CLOSE))
    assert bridge.command_for(1).command == EXTEND
    put(session, keys.override("d1"), Override(device="d1", seq=1, pressed=True, wall_time_ns=1))
    bridge.event("override_pressed")
    assert bridge.command_for(1, source="override").command == RETRACT
    put(session, keys.intent("d1"), intent_message(2, Intent.CLOSE))
    assert bridge.command_for(2, source="override").command == RETRACT  # the override wins
    state = bridge.states.expect(lambda s: s.override_pressed, what="override in the state")
    assert state.command == RETRACT
    put(session, keys.override("d1"), Override(device="d1", seq=2, pressed=False, wall_time_ns=2))
    bridge.event("override_released")
    assert bridge.command_for(2, source="override").command == EXTEND
    put(session, keys.intent("d1"), intent_message(3, Intent.OPEN))
    assert bridge.command_for(3).command == RETRACT  # classifier control again


def test_watchdog_holds_when_intents_stop(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    bridge = Bridge(collect, "d1")
    start_bridge(start_service, ["d1"], "--watchdog-timeout-ms", "100")
    put(session, keys.intent("d1"), intent_message(1, Intent.OPEN))
    bridge.command_for(1)
    hold = bridge.event("watchdog_hold", clock="wall_time")
    assert hold.severity == "warning"
    held = bridge.command_for(1, source="watchdog")
    assert held.command == RETRACT  # the command the classifier resumes from
    bridge.states.expect(lambda s: s.holding, what="a held motor")
    put(session, keys.intent("d1"), intent_message(2, Intent.RELAX))
    bridge.event("watchdog_release")
    assert bridge.command_for(2).command == RETRACT


def test_sensor_time_watchdog_and_stale_intents(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    bridge = Bridge(collect, "d1")
    # A long wall-time timeout, so that only sensor time can trigger the hold here.
    start_bridge(start_service, ["d1"], "--watchdog-timeout-ms", "1000")
    put(session, keys.intent("d1"), intent_message(1, Intent.OPEN, sensor_time_ns=1_000 * MS))
    bridge.command_for(1)
    put(session, keys.features("d1"), feature_tick(1, 2_600 * MS))
    bridge.event("watchdog_hold", clock="sensor_time")
    put(session, keys.intent("d1"), intent_message(2, Intent.OPEN, sensor_time_ns=1_100 * MS))
    bridge.event("rejected", reason="stale_intent")
    put(session, keys.intent("d1"), intent_message(3, Intent.CLOSE, sensor_time_ns=2_600 * MS))
    assert bridge.command_for(3).command == EXTEND
    assert [m.seq for m in bridge.commands.seen if m.source == "classifier"] == [1, 3]


def test_model_announcements_change_the_accepted_versions(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    bridge = Bridge(collect, "d1")
    start_bridge(start_service, ["d1"])
    put(session, keys.intent("d1"), intent_message(1, Intent.OPEN, model_version=3))
    bridge.event("rejected", reason="unknown_model_version")  # two ahead: rejected at once
    put(session, keys.model("d1"), model_announcement(2))
    accepted = bridge.event("model_accepted")
    assert accepted.details["accepted_model_versions"] == [1, 2]
    put(session, keys.intent("d1"), intent_message(2, Intent.OPEN, model_version=2))
    assert bridge.command_for(2).model_version == 2
    put(session, keys.intent("d1"), intent_message(3, Intent.OPEN, model_version=1))
    assert bridge.command_for(3).model_version == 1  # the previous version is still accepted


def test_an_intent_that_overtakes_its_model_announcement_waits_for_it(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    bridge = Bridge(collect, "d1")
    start_bridge(start_service, ["d1"])
    put(session, keys.intent("d1"), intent_message(1, Intent.OPEN))
    assert bridge.command_for(1).command == RETRACT
    # Inference adopted version 2 and published with it before the bridge got the announcement.
    put(session, keys.intent("d1"), intent_message(2, Intent.CLOSE, model_version=2))
    held = bridge.event("intents_held")
    assert held.details == {"seq": 2, "model_version": 2}
    assert [m.seq for m in bridge.commands.drain()] == []  # the motor did not move on it
    put(session, keys.intent("d1"), intent_message(3, Intent.RELAX, model_version=2))
    put(session, keys.model("d1"), model_announcement(2))
    accepted = bridge.event("model_accepted")
    assert accepted.details["released_intents"] >= 1  # 3 may come after the announcement
    second, third = bridge.command_for(2), bridge.command_for(3)
    assert (second.command, second.model_version) == (EXTEND, 2)
    assert (third.command, third.model_version) == (EXTEND, 2)  # relax repeats CLOSE's command
    assert [m.seq for m in bridge.commands.seen] == [1, 2, 3]  # one command per tick, in order
    bridge.events.drain()
    assert not any(e.kind == "rejected" for e in bridge.events.seen)


def test_held_intents_are_rejected_when_their_model_is_never_announced(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    bridge = Bridge(collect, "d1")
    start_bridge(start_service, ["d1"], "--watchdog-timeout-ms", "300")
    put(session, keys.intent("d1"), intent_message(1, Intent.OPEN))
    assert bridge.command_for(1).command == RETRACT
    put(session, keys.intent("d1"), intent_message(2, Intent.CLOSE, model_version=2))
    bridge.event("intents_held")
    rejected = bridge.event("rejected", reason="unknown_model_version", count=1)
    assert "not announced within" in rejected.text
    # Meanwhile the watchdog held the motor on wall time, where OPEN had put it.
    assert bridge.command_for(1, source="watchdog").command == RETRACT
    bridge.commands.drain()
    assert not any(m.seq == 2 for m in bridge.commands.seen)
    put(session, keys.model("d1"), model_announcement(2))  # too late for seq 2
    assert bridge.event("model_accepted").details["released_intents"] == 0
    put(session, keys.intent("d1"), intent_message(3, Intent.RELAX, model_version=2))
    assert bridge.command_for(3).command == RETRACT  # CLOSE was never applied


def test_a_held_intent_makes_the_bridge_ask_for_its_model_version(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    server = ModelServer(session, version=1)
    bridge = Bridge(collect, "d1")
    start_bridge(start_service, ["d1"], "--query-model")
    assert server.next_query() == 1  # the start-up query: nothing newer than the bridge's
    server.version = 2  # the announcement of version 2 never reaches the bridge
    put(session, keys.intent("d1"), intent_message(1, Intent.OPEN, model_version=2))
    bridge.event("intents_held")
    assert server.next_query() == 2
    command = bridge.command_for(1)
    assert (command.command, command.model_version) == (RETRACT, 2)
    assert bridge.event("model_accepted").details["accepted_model_versions"] == [1, 2]
    server.close()


def test_an_intent_refused_by_the_bridge_can_be_resent_with_its_seq(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    bridge = Bridge(collect, "d1")
    start_bridge(start_service, ["d1"])
    put(session, keys.intent("d1"), intent_message(5, Intent.OPEN, model_version=7))
    bridge.event("rejected", reason="unknown_model_version")
    put(session, keys.intent("d1"), intent_message(5, Intent.OPEN))  # corrected, same seq
    assert bridge.command_for(5).command == RETRACT
    put(session, keys.intent("d1"), intent_message(5, Intent.CLOSE))  # a true duplicate
    bridge.event("rejected", reason="duplicate_seq")
    put(session, keys.intent("d1"), intent_message(6, Intent.RELAX))
    assert bridge.command_for(6).command == RETRACT
    assert [m.seq for m in bridge.commands.seen] == [5, 6]


def test_two_devices_never_mix(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    d1, d2 = Bridge(collect, "d1"), Bridge(collect, "d2")
    start_bridge(start_service, ["d1", "d2"])
    for seq in (1, 2, 3):  # the same seq numbers on both: sequences are per device
        put(session, keys.intent("d1"), intent_message(seq, Intent.OPEN))
        put(session, keys.intent("d2"), intent_message(seq, Intent.CLOSE, device="d2"))
        assert d1.command_for(seq).command == RETRACT
        assert d2.command_for(seq).command == EXTEND
    put(session, keys.override("d1"), Override(device="d1", seq=1, pressed=True, wall_time_ns=1))
    d1.event("override_pressed")
    put(session, keys.intent("d2"), b"garbage")
    d2.event("rejected", reason="not_json")
    put(session, keys.intent("d2"), intent_message(4, Intent.RELAX, device="d2"))
    assert d2.command_for(4).command == EXTEND  # d1's override does not reach d2
    d1.states.expect(lambda s: s.position_counts > 500, what="d1 retracting")
    d2_state = d2.states.expect(lambda s: not s.holding, what="d2 released")
    assert d2_state.position_counts == pytest.approx(0.0, abs=1.0)
    assert not d2_state.override_pressed
    for collector in (d1.commands, d1.states, d1.events, d2.commands, d2.states, d2.events):
        collector.drain()
    assert all(m.device == "d1" for m in d1.commands.seen + d1.states.seen + d1.events.seen)
    assert all(m.device == "d2" for m in d2.commands.seen + d2.states.seen + d2.events.seen)
    assert not any(e.kind.startswith("override") for e in d2.events.seen)
    assert not any(e.kind == "rejected" for e in d1.events.seen)


def test_a_flood_of_bad_input_is_counted_but_events_are_rate_limited(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    bridge = Bridge(collect, "d1")
    start_bridge(start_service, ["d1"], "--event-interval-s", "0.5")
    for _ in range(200):
        put(session, keys.intent("d1"), b"\x00")
    summary = bridge.event("rejected", reason="not_json", count=200)
    assert summary.details["suppressed"] >= 1
    rejections = [e for e in bridge.events.seen if e.kind == "rejected"]
    assert len(rejections) <= 3


def test_bad_settings_exit_with_usage_error(router_endpoint: str) -> None:
    command = [sys.executable, "-m", "orthosis_services.motor_bridge", "--connect", router_endpoint]
    missing = subprocess.run(command, capture_output=True, timeout=60, check=False)
    assert missing.returncode == 2
    assert b"devices" in missing.stderr
    invalid = subprocess.run(
        [*command, "--device", "a/b"], capture_output=True, timeout=60, check=False
    )
    assert invalid.returncode == 2
    assert b"a/b" in invalid.stderr


def test_no_router_exits_with_an_error() -> None:
    command = [
        sys.executable, "-m", "orthosis_services.motor_bridge", "--device", "d1",
        "--connect", f"tcp/127.0.0.1:{free_port()}",
    ]  # fmt: skip
    result = subprocess.run(command, capture_output=True, timeout=60, check=False)
    assert result.returncode == 1
    assert b"cannot open a Zenoh client session" in result.stderr


def test_a_starting_bridge_asks_the_model_queryable_for_the_current_version(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    server = ModelServer(session, version=3)
    bridge = Bridge(collect, "d1")
    start_bridge(start_service, ["d1"], "--query-model")
    accepted = bridge.event("model_accepted")
    assert accepted.details["accepted_model_versions"] == [1, 3]
    put(session, keys.intent("d1"), intent_message(1, Intent.OPEN, model_version=3))
    assert bridge.command_for(1).model_version == 3
    server.close()


def test_a_starting_bridge_takes_the_newest_versions_of_every_queryable(
    session: zenoh.Session, router_endpoint: str, collect: Collect, start_service: StartService
) -> None:
    # Inference has not adopted the oracle's latest update yet: the two serve different versions.
    with zenoh.open(client_config(router_endpoint)) as oracle_session:
        inference, oracle = ModelServer(session, version=3), ModelServer(oracle_session, version=4)
        bridge = Bridge(collect, "d1")
        start_bridge(start_service, ["d1"], "--query-model")
        accepted = bridge.event("model_accepted", accepted_model_versions=[3, 4])
        assert accepted.details["model_version"] == 4
        put(session, keys.intent("d1"), intent_message(1, Intent.OPEN, model_version=3))
        assert bridge.command_for(1).model_version == 3
        put(session, keys.intent("d1"), intent_message(2, Intent.OPEN, model_version=4))
        assert bridge.command_for(2).model_version == 4
        inference.close()
        oracle.close()


def test_a_killed_bridge_restarts_held_and_follows_intents_again(
    session: zenoh.Session, collect: Collect, start_service: StartService
) -> None:
    bridge = Bridge(collect, "d1")
    process = start_bridge(start_service, ["d1"])
    put(session, keys.intent("d1"), intent_message(1, Intent.OPEN))
    assert bridge.command_for(1).command == RETRACT
    assert process.kill() == -signal.SIGKILL
    assert process.killed
    restarted_ns = time.time_ns()
    process.restart()  # and at teardown the new process must stop cleanly, the kill aside
    # A new process: held from start, whatever the previous one did.
    state = bridge.states.expect(
        lambda s: s.wall_time_ns > restarted_ns, what="a state of the restarted bridge"
    )
    assert state.holding
    put(session, keys.intent("d1"), intent_message(2, Intent.CLOSE))
    assert bridge.command_for(2).command == EXTEND
    assert "restarted" in process.log()
