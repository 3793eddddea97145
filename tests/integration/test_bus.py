"""The shared bus layer: settings → zenoh.Config, sequence checks, rejection reporting, and
over a real router the inbox, typed publishing, presence, start-up queries and the runtime."""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh

from orthosis.intents import Intent
from orthosis.wire import keys
from orthosis.wire.messages import (
    Event,
    IntentMessage,
    ModelAnnouncement,
    MotorState,
    Override,
    encode,
)
from orthosis_services import bus
from tests.integration.conftest import Collector, client_config, free_port

MS = 1_000_000


def intent(seq: int, *, device: str = "d1", sensor_time_ns: int | None = None) -> IntentMessage:
    return IntentMessage(
        device=device,
        seq=seq,
        sensor_time_ns=seq * 10 * MS if sensor_time_ns is None else sensor_time_ns,
        intent=Intent.OPEN,
        ensemble_probabilities=[0.1, 0.8, 0.1],
        model_version=1,
        config_version=0,
    )


class FakeClock:
    def __init__(self) -> None:
        self.now_ns = 0

    def __call__(self) -> int:
        return self.now_ns


# --- settings and zenoh.Config ----------------------------------------------------------


def parse_bus_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(argument_default=argparse.SUPPRESS)
    bus.add_service_arguments(parser)
    return parser.parse_args(argv)


def test_defaults_connect_a_client_to_the_local_router(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("ORTHOSIS_ZENOH_"):
            monkeypatch.delenv(name)
    settings = bus.bus_settings_from_args(parse_bus_args([]))
    config = bus.make_zenoh_config(settings)
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/endpoints")) == [bus.DEFAULT_ENDPOINT]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def test_a_router_connects_nowhere_by_default() -> None:
    settings = bus.BusSettings(mode="router", listen=["tcp/127.0.0.1:7447"])
    assert settings.connect_endpoints == []
    config = bus.make_zenoh_config(settings)
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_command_line_beats_environment_beats_settings_file(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    settings_file = tmp_path / "orthosis.env"
    settings_file.write_text("ORTHOSIS_ZENOH_MODE=peer\nORTHOSIS_ZENOH_LISTEN=tcp/0.0.0.0:1\n")
    monkeypatch.setenv("ORTHOSIS_ZENOH_CONNECT", "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447")
    monkeypatch.setenv("ORTHOSIS_ZENOH_MODE", "client")
    args = parse_bus_args(["--mode", "router", "--settings-file", str(settings_file)])
    settings = bus.bus_settings_from_args(args)
    assert settings.mode == "router"  # command line
    assert settings.connect == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]  # environment
    assert settings.listen == ["tcp/0.0.0.0:1"]  # settings file


def test_one_settings_file_serves_several_services_but_typos_are_refused(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    settings_file = tmp_path / "orthosis.env"
    settings_file.write_text("ORTHOSIS_ZENOH_MODE=peer\nORTHOSIS_MOTOR_BRIDGE_DEVICES=d1\n")
    args = parse_bus_args(["--settings-file", str(settings_file)])
    assert bus.bus_settings_from_args(args).mode == "peer"
    monkeypatch.setenv("ORTHOSIS_ZENOH_CONECT", "tcp/127.0.0.1:1")
    with pytest.raises(bus.UnknownSettingError, match="ORTHOSIS_ZENOH_CONECT"):
        bus.bus_settings_from_args(args)
    with pytest.raises(bus.UnknownSettingError, match="does not exist"):
        bus.load_settings(bus.BusSettings, {}, tmp_path / "missing.env")


def test_invalid_bus_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="proto/address"):
        bus.BusSettings(connect=["127.0.0.1:7447"])
    with pytest.raises(ValueError, match="needs at least one connect endpoint"):
        bus.BusSettings(mode="client", connect=[])


# --- sequence guard ---------------------------------------------------------------------


def accept(
    guard: bus.SequenceGuard, stream: str, seq: int, sensor_time_ns: int | None, at_ns: int
) -> bus.SequenceViolation | None:
    """What the inbox does with a message its handler accepts: check, then commit."""
    violation = guard.check(stream, seq, sensor_time_ns, at_ns)
    if violation is None:
        guard.commit(stream, seq, sensor_time_ns, at_ns)
    return violation


def test_sequence_guard_rejects_duplicates_reordering_and_time_going_back() -> None:
    guard = bus.SequenceGuard()
    assert accept(guard, "k", 5, 50, 0) is None
    assert accept(guard, "k", 7, 70, 1) is None  # a gap: lossy topics drop samples
    duplicate = accept(guard, "k", 7, 70, 2)
    assert duplicate is not None
    assert duplicate.reason == "duplicate_seq"
    reordered = accept(guard, "k", 6, 60, 3)
    assert reordered is not None
    assert reordered.reason == "out_of_order_seq"
    backwards = accept(guard, "k", 8, 10, 4)
    assert backwards is not None
    assert backwards.reason == "time_went_backwards"
    assert accept(guard, "other", 1, 0, 5) is None  # streams are independent
    assert accept(guard, "k", 8, 80, 6) is None


def test_sequence_guard_advances_only_on_commit() -> None:
    guard = bus.SequenceGuard()
    assert accept(guard, "k", 5, 50, 0) is None
    assert guard.check("k", 6, 60, 1) is None  # checked, but its handler refused it
    assert guard.check("k", 6, 60, 2) is None  # so the resend is no duplicate
    guard.commit("k", 6, 60, 2)
    duplicate = guard.check("k", 6, 60, 3)
    assert duplicate is not None
    assert duplicate.reason == "duplicate_seq"
    assert guard.check("k", 5, 50, 4) is not None  # older than the committed one


def test_sequence_guard_follows_a_restarted_source() -> None:
    guard = bus.SequenceGuard(resync_after_s=1.0, restart_run=3)
    assert accept(guard, "k", 1000, None, 0) is None
    assert accept(guard, "k", 0, None, 1) is not None
    assert accept(guard, "k", 1, None, 2) is not None
    assert accept(guard, "k", 2, None, 3) is None  # three in a row: a new numbering
    assert accept(guard, "k", 3, None, 4) is None
    assert accept(guard, "k", 1, None, 5) is not None  # the new numbering holds
    # After a silence longer than resync_after_s, any seq starts the stream again.
    assert accept(guard, "k", 0, None, 5 + 1_000_000_001) is None


def test_a_refused_first_message_of_a_new_numbering_can_be_resent() -> None:
    guard = bus.SequenceGuard(resync_after_s=1.0, restart_run=2)
    assert accept(guard, "k", 1000, None, 0) is None
    assert guard.check("k", 0, None, 2_000_000_000) is None  # after a silence; refused
    assert accept(guard, "k", 0, None, 2_000_000_001) is None  # its resend
    assert accept(guard, "k", 1, None, 2_000_000_002) is None
    assert accept(guard, "k", 0, None, 2_000_000_003) is not None  # the new numbering holds


def test_repeated_duplicates_never_look_like_a_restart() -> None:
    guard = bus.SequenceGuard(restart_run=2)
    accept(guard, "k", 10, None, 0)
    assert all(accept(guard, "k", 10, None, t) is not None for t in range(1, 50))


# --- rejection reporting ----------------------------------------------------------------


def test_invalid_reasons_name_what_was_wrong() -> None:
    good = encode(intent(1))
    cases = {
        b"\xff\xfe": "not_json",
        b"[1, 2]": "not_json",
        good.replace(b"0.8", b"NaN"): "non_finite",
        good.replace(b"[0.1,0.8,0.1]", b"[0.1]"): "wrong_length",
        good.replace(b'"seq":1,', b""): "missing_field",
        good.replace(b'"seq":1,', b'"seq":1,"x":0,'): "unknown_field",
        good.replace(b'"schema_version":1', b'"schema_version":2'): "wrong_schema_version",
        good.replace(b'"intent":1', b'"intent":9'): "invalid_value",
    }
    for payload, reason in cases.items():
        assert bus.rejections.invalid_reason(IntentMessage, payload) == reason, payload


def test_reporter_counts_everything_but_rate_limits_events() -> None:
    clock, events = FakeClock(), list[Event]()
    reporter = bus.RejectionReporter("svc", events.append, min_interval_s=1.0, clock_ns=clock)
    for _ in range(10):
        reporter.reject("d1", "intent", "not_json", "bad")
    reporter.reject("d1", "intent", "non_finite", "nan")  # another reason: its own event
    assert reporter.counter.total(device="d1", reason="not_json") == 10
    assert reporter.counter.total(device="d1") == 11
    assert [(e.details["reason"], e.details["count"]) for e in events] == [
        ("not_json", 1),
        ("non_finite", 1),
    ]
    reporter.flush()
    assert len(events) == 2  # the interval has not passed yet
    clock.now_ns = 1_000_000_000
    reporter.flush()
    summary = events[-1]
    assert summary.details == {
        "topic": "intent",
        "reason": "not_json",
        "count": 10,
        "suppressed": 8,
    }
    assert "8 more like it suppressed" in summary.text
    reporter.flush()
    assert len(events) == 3  # nothing more to report


def test_reporter_without_a_device_counts_and_logs_only() -> None:
    events = list[Event]()
    reporter = bus.RejectionReporter("svc", events.append)
    reporter.reject(None, "intent", "unknown_device", "bad key")
    assert reporter.counter.snapshot() == {bus.RejectionKey("?", "intent", "unknown_device"): 1}
    assert events == []


# --- over a real router -----------------------------------------------------------------


def wait_matched(publisher: zenoh.Publisher, timeout_s: float = 10.0) -> None:
    """Wait until the router knows a subscriber for ``publisher`` (no blind sleep)."""
    statuses: queue.Queue[bool] = queue.Queue()
    listener = publisher.declare_matching_listener(zenoh.handlers.FifoChannel(16))

    def pump() -> None:
        try:
            for status in listener.handler:
                statuses.put(status.matching)
        except zenoh.ZError:
            pass

    thread = threading.Thread(target=pump, daemon=True)
    thread.start()
    try:
        while not statuses.get(timeout=timeout_s):
            pass
    finally:
        listener.undeclare()  # type: ignore[no-untyped-call]  # stub lacks "-> None"
        thread.join(5.0)


class InboxHarness:
    """An inbox on one session, a publisher of intents on another, and what the handler got."""

    def __init__(self, session: zenoh.Session, publisher_session: zenoh.Session) -> None:
        self.events = list[Event]()
        self.reporter = bus.RejectionReporter("test", self.events.append)
        self.inbox = bus.Inbox(session, self.reporter)
        self.received = list[bus.Received[IntentMessage]]()
        self.handler_threads = set[int]()
        self.refuse_once = {13}  # the handler refuses these seqs the first time only
        self.subscription = self.inbox.subscribe(keys.intent("d1"), IntentMessage, self.on_intent)
        self.publisher = publisher_session.declare_publisher(keys.intent("d1"))
        wait_matched(self.publisher)

    def on_intent(self, received: bus.Received[IntentMessage]) -> None:
        self.handler_threads.add(threading.get_ident())
        seq = received.message.seq
        if seq in self.refuse_once:
            self.refuse_once.discard(seq)
            raise bus.InputRejectedError("unlucky", f"seq {seq} is refused by the handler once")
        self.received.append(received)

    def dispatch_until(self, condition: Callable[[], bool], timeout_s: float = 10.0) -> None:
        deadline = threading.Event()
        timer = threading.Timer(timeout_s, deadline.set)
        timer.start()
        try:
            while not condition():
                assert not deadline.is_set(), "condition not met in time"
                self.inbox.dispatch(0.05)
        finally:
            timer.cancel()

    def close(self) -> None:
        self.publisher.undeclare()  # type: ignore[no-untyped-call]  # stub lacks "-> None"
        self.inbox.close()


@pytest.fixture
def harness(router_endpoint: str, session: zenoh.Session) -> Any:
    with zenoh.open(client_config(router_endpoint)) as publisher_session:
        harness = InboxHarness(session, publisher_session)
        yield harness
        harness.close()


def test_inbox_hands_valid_messages_to_the_worker_thread(harness: InboxHarness) -> None:
    for seq in (1, 2, 3):
        harness.publisher.put(encode(intent(seq)))
    harness.dispatch_until(lambda: len(harness.received) == 3)
    assert [r.message.seq for r in harness.received] == [1, 2, 3]
    assert harness.handler_threads == {threading.get_ident()}
    first = harness.received[0]
    assert (first.key, first.topic, first.device) == ("orthosis/d1/intent", "intent", "d1")


def test_inbox_rejects_bad_input_and_keeps_going(harness: InboxHarness) -> None:
    bad = [
        b"nonsense",
        encode(intent(1)).replace(b"0.8", b"Infinity"),
        encode(intent(2, device="d2")),
    ]
    for payload in [*bad, encode(intent(20))]:
        harness.publisher.put(payload)
    harness.dispatch_until(lambda: any(r.message.seq == 20 for r in harness.received))
    assert [r.message.seq for r in harness.received] == [20]
    counts = {key.reason: n for key, n in harness.reporter.counter.snapshot().items()}
    assert counts == {"not_json": 1, "non_finite": 1, "unknown_device": 1}
    assert {e.details["reason"] for e in harness.events} == set(counts)
    assert all(e.device == "d1" and e.service == "test" for e in harness.events)


def test_a_message_the_handler_refused_does_not_consume_its_seq(harness: InboxHarness) -> None:
    for seq in (12, 13, 13, 13, 12, 14):  # 13 is refused once, then resent twice
        harness.publisher.put(encode(intent(seq)))
    harness.dispatch_until(lambda: any(r.message.seq == 14 for r in harness.received))
    assert [r.message.seq for r in harness.received] == [12, 13, 14]
    counts = {key.reason: n for key, n in harness.reporter.counter.snapshot().items()}
    # The refused 13 did not count as received; the second resend and the late 12 did not pass.
    assert counts == {"unlucky": 1, "duplicate_seq": 1, "out_of_order_seq": 1}


def test_a_mailbox_gets_offers_only_and_validates_them(
    session: zenoh.Session, router_endpoint: str
) -> None:
    reporter = bus.RejectionReporter("test", lambda _event: None)
    live, replies = list[int](), list[int]()
    announcement = ModelAnnouncement(
        device="d1", model_version=4, oracle_updates=0, sensor_time_ns=0, tick=0, model={}
    )
    with (
        zenoh.open(client_config(router_endpoint)) as other,
        bus.Inbox(session, reporter) as inbox,
    ):
        inbox.subscribe(
            keys.model("d1"), ModelAnnouncement, lambda r: live.append(r.message.model_version)
        )
        mailbox = inbox.mailbox(
            keys.model("d1"), ModelAnnouncement, lambda r: replies.append(r.message.model_version)
        )
        publisher = other.declare_publisher(keys.model("d1"))
        wait_matched(publisher)
        publisher.put(encode(announcement.model_copy(update={"model_version": 5})))
        mailbox.offer(keys.model("d1"), encode(announcement))
        mailbox.offer(keys.model("d1"), b"not json")
        deadline = threading.Event()
        timer = threading.Timer(10.0, deadline.set)
        timer.start()
        while not (live and replies) and not deadline.is_set():
            inbox.dispatch(0.05)
        timer.cancel()
        inbox.dispatch(0.0)
        publisher.undeclare()  # type: ignore[no-untyped-call]  # stub lacks "-> None"
    assert (live, replies) == ([5], [4])  # the published one reached the subscription only
    assert reporter.counter.total(topic="model", reason="not_json") == 1


def test_urgent_input_is_handled_first_and_overflow_is_counted(
    session: zenoh.Session,
) -> None:
    reporter = bus.RejectionReporter("test", lambda _event: None)
    order: list[str] = []
    with bus.Inbox(session, reporter, capacity=3) as inbox:
        normal = inbox.subscribe(keys.intent("d1"), IntentMessage, lambda r: order.append("intent"))
        urgent = inbox.subscribe(
            keys.override("d1"),
            Override,
            lambda r: order.append("override"),
            precedence=bus.Precedence.URGENT,
        )
        normal.offer(keys.intent("d1"), encode(intent(1)))
        normal.offer(keys.intent("d1"), encode(intent(2)))
        urgent.offer(
            keys.override("d1"),
            encode(Override(device="d1", seq=1, pressed=True, wall_time_ns=0)),
        )
        normal.offer(keys.intent("d1"), encode(intent(3)))  # the queue is full
        assert inbox.dispatch(0.0) == 3
    assert order == ["override", "intent", "intent"]
    assert reporter.counter.total(reason="inbox_full") == 1


def test_typed_publisher_uses_the_delivery_class(
    session: zenoh.Session, router_endpoint: str, collect: Any
) -> None:
    raw = session.declare_subscriber(keys.motor_state("d1"), zenoh.handlers.FifoChannel(8))
    states: Collector[MotorState] = collect(keys.motor_state("d1"), MotorState)
    with zenoh.open(client_config(router_endpoint)) as other:
        publisher = bus.TypedPublisher(
            other, keys.motor_state("d1"), MotorState, bus.Delivery.DATA_STREAM
        )
        with pytest.raises(TypeError, match="publishes MotorState"):
            publisher.put(intent(1))  # type: ignore[arg-type]  # the point of the test
        state = MotorState(
            device="d1", seq=0, sensor_time_ns=0, position_counts=1.0, velocity_counts_per_s=0.0,
            command=0, holding=True, override_pressed=False, wall_time_ns=0,
        )  # fmt: skip
        wait_matched(publisher.zenoh_publisher)
        publisher.put(state)
        assert states.expect(lambda m: True, what="the state") == state
        sample = raw.recv()
        assert sample.congestion_control == zenoh.CongestionControl.DROP
        assert sample.priority == zenoh.Priority.DATA_HIGH
        assert str(sample.encoding) == "application/json"
        publisher.close()
    raw.undeclare()  # type: ignore[no-untyped-call]  # stub lacks "-> None"


def test_presence_is_waited_for_and_times_out_naming_the_missing(
    session: zenoh.Session, router_endpoint: str
) -> None:
    with (
        zenoh.open(client_config(router_endpoint)) as service_session,
        bus.Presence(service_session, "svc", ["d1", "d2"]) as presence,
    ):
        assert presence.keys == [keys.alive("d1", "svc"), keys.alive("d2", "svc")]
        bus.wait_for_presence(session, presence.keys, timeout_s=10.0)
        with pytest.raises(bus.PresenceTimeoutError) as missing:
            bus.wait_for_presence(session, [*presence.keys, keys.alive("d3", "svc")], 0.2)
        assert missing.value.missing == [keys.alive("d3", "svc")]


def test_query_into_feeds_replies_through_the_inbox(
    session: zenoh.Session, router_endpoint: str
) -> None:
    announcement = ModelAnnouncement(
        device="d1", model_version=4, oracle_updates=0, sensor_time_ns=0, tick=0, model={}
    )
    got: list[int] = []
    stop = threading.Event()
    reporter = bus.RejectionReporter("test", lambda _event: None)
    with (
        zenoh.open(client_config(router_endpoint)) as oracle_session,
        bus.Inbox(session, reporter) as inbox,
    ):
        queryable = oracle_session.declare_queryable(
            keys.model("d1"), zenoh.handlers.FifoChannel(8)
        )

        def serve() -> None:
            try:
                for query in queryable.handler:
                    with query:
                        query.reply(keys.model("d1"), encode(announcement))
            except zenoh.ZError:
                pass

        server = threading.Thread(target=serve, daemon=True)
        server.start()
        models = inbox.subscribe(
            keys.model("d1"), ModelAnnouncement, lambda r: got.append(r.message.model_version)
        )
        assert bus.query_into(session, keys.model("d1"), models, stop=stop, retry_interval_s=0.1)
        inbox.dispatch(5.0)
        assert got == [4]
        queryable.undeclare()  # type: ignore[no-untyped-call]  # stub lacks "-> None"
        server.join(5.0)
        assert not bus.query_into(
            session, keys.model("d1"), models, stop=stop, attempts=2, timeout_s=0.2,
            retry_interval_s=0.01,
        )  # fmt: skip


def test_run_service_exit_codes(router_endpoint: str) -> None:
    settings = bus.BusSettings(connect=[router_endpoint])

    def stops_itself(session: zenoh.Session, stop: threading.Event) -> None:
        assert not session.is_closed()
        stop.set()

    def fails(_session: zenoh.Session, _stop: threading.Event) -> None:
        raise RuntimeError("boom")

    assert bus.run_service("ok", settings, stops_itself) == 0
    assert bus.run_service("failing", settings, fails) == 1
    nowhere = bus.BusSettings(connect=[f"tcp/127.0.0.1:{free_port()}"])
    assert bus.run_service("lonely", nowhere, stops_itself) == 1


def test_sigterm_sets_the_stop_event_and_handlers_are_restored() -> None:
    before = signal.getsignal(signal.SIGTERM)
    stop = threading.Event()
    with bus.stop_on_signals(stop):
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(5.0)
    assert signal.getsignal(signal.SIGTERM) is before
