"""The shared bus layer: settings → zenoh.Config, sequence checks, rejection reporting, and
over a real router the inbox, typed publishing, presence, start-up queries and the runtime."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

import pytest
import zenoh

from orthosis.wire import keys
from orthosis.wire.messages import (
    Event,
    IntentMessage,
    ModelAnnouncement,
    MotorState,
    Override,
    encode,
)
from orthosis.wire.tick_batches import BatchItem, encode_batch
from orthosis_services import bus
from tests.integration.conftest import Collector, client_config, free_port
from tests.message_builders import intent_message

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
        # Intents travel in batches (orthosis.wire.tick_batches), as the services send them.
        self.publisher = publisher_session.declare_publisher(keys.batch("intent", "test"))
        wait_matched(self.publisher)

    def put(self, payload: bytes) -> None:
        self.publisher.put(encode_batch([BatchItem("d1", "intent", payload)]))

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
        harness.put(encode(intent_message(seq)))
    harness.dispatch_until(lambda: len(harness.received) == 3)
    assert [r.message.seq for r in harness.received] == [1, 2, 3]
    assert harness.handler_threads == {threading.get_ident()}
    first = harness.received[0]
    assert (first.key, first.topic, first.device) == ("orthosis/d1/intent", "intent", "d1")


def test_inbox_rejects_bad_input_and_keeps_going(harness: InboxHarness) -> None:
    bad = [
        b"nonsense",
        encode(intent_message(1)).replace(b"0.8", b"Infinity"),
        encode(intent_message(2, device="d2")),
    ]
    for payload in [*bad, encode(intent_message(20))]:
        harness.put(payload)
    harness.dispatch_until(lambda: any(r.message.seq == 20 for r in harness.received))
    assert [r.message.seq for r in harness.received] == [20]
    counts = {key.reason: n for key, n in harness.reporter.counter.snapshot().items()}
    assert counts == {"not_json": 1, "non_finite": 1, "unknown_device": 1}
    assert {e.details["reason"] for e in harness.events} == set(counts)
    assert all(e.device == "d1" and e.service == "test" for e in harness.events)


def test_a_message_the_handler_refused_does_not_consume_its_seq(harness: InboxHarness) -> None:
    for seq in (12, 13, 13, 13, 12, 14):  # 13 is refused once, then resent twice
        harness.put(encode(intent_message(seq)))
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
        normal.offer(keys.intent("d1"), encode(intent_message(1)))
        normal.offer(keys.intent("d1"), encode(intent_message(2)))
        urgent.offer(
            keys.override("d1"),
            encode(Override(device="d1", seq=1, pressed=True, wall_time_ns=0)),
        )
        normal.offer(keys.intent("d1"), encode(intent_message(3)))  # the queue is full
        assert inbox.dispatch(0.0) == 3
    assert order == ["override", "intent", "intent"]
    assert reporter.counter.total(reason="inbox_full") == 1


def test_typed_publisher_uses_the_delivery_class(
    session: zenoh.Session, router_endpoint: str, collect: Any
) -> None:
    raw = session.declare_subscriber(keys.motor_state("d1"), zenoh.handlers.FifoChannel(8))
    states: Collector[MotorState] = collect(keys.motor_state("d1"), MotorState)
    with zenoh.open(client_config(router_endpoint)) as other:
        with pytest.raises(ValueError, match="stream topic"):
            bus.TypedPublisher(other, keys.motor_state("d1"), MotorState, bus.Delivery.DATA_STREAM)
        sink = bus.BatchSink(other, "test")
        publisher = bus.StreamPublisher(other, sink, keys.motor_state("d1"), MotorState)
        with pytest.raises(TypeError, match="publishes MotorState"):
            publisher.put(intent_message(1))  # type: ignore[arg-type]  # the point of the test
        state = MotorState(
            device="d1", seq=0, sensor_time_ns=0, position_counts=1.0, velocity_counts_per_s=0.0,
            command=0, holding=True, override_pressed=False, wall_time_ns=0,
        )  # fmt: skip
        wait_matched(publisher.zenoh_publisher)
        publisher.put(state)
        assert states.expect(lambda m: True, what="the state") == state
        sample = raw.recv()
        assert sample.congestion_control == zenoh.CongestionControl.DROP
        assert sample.priority == zenoh.Priority.DATA  # the monitors' copy: below batches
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


def test_a_present_service_answers_over_the_data_path_until_it_closes(
    session: zenoh.Session, router_endpoint: str
) -> None:
    with zenoh.open(client_config(router_endpoint)) as service_session:
        presence = bus.Presence(service_session, "svc", ["d1", "d2"])
        bus.wait_until_reachable(session, presence.keys, timeout_s=10.0)
        with pytest.raises(bus.PresenceTimeoutError) as unreachable:
            bus.wait_until_reachable(session, [*presence.keys, keys.alive("d3", "svc")], 0.5)
        assert unreachable.value.missing == [keys.alive("d3", "svc")]
        assert "unreachable" in str(unreachable.value)
        presence.close()
        with pytest.raises(bus.PresenceTimeoutError) as closed:
            bus.wait_until_reachable(session, presence.keys, 0.5)
        assert closed.value.missing == presence.keys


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
