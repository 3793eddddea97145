"""The Foxglove bridge as a real process between a real Zenoh router and a real WebSocket
client speaking the Foxglove protocol: it advertises each topic with the recordings' JSON
schema, serves what the bus carries, refuses whatever a client tries to publish, and skips
(counting) malformed messages while it keeps serving."""

from __future__ import annotations

import json
import queue
import re
import struct
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import jsonschema_rs
import pytest
import zenoh
from websockets.sync.client import ClientConnection, connect
from websockets.typing import Subprotocol

from orthosis.wire import keys
from orthosis.wire.messages import (
    IntentMessage,
    JointAngleSample,
    Message,
    Override,
    decode,
    encode,
)
from orthosis.wire.topic_schemas import json_schema, schema_name
from tests.integration.conftest import ServiceProcess, StartService
from tests.message_builders import MS, intent_message

# The subprotocol foxglove-sdk 0.30 serves (it refuses the older "foxglove.websocket.v1").
SUBPROTOCOL = Subprotocol("foxglove.sdk.v1")
MESSAGE_DATA = 0x01  # server → client: uint32 subscription id, uint64 timestamp, payload
CLIENT_MESSAGE_DATA = 0x01  # client → server: uint32 client channel id, payload
SERVICE_CALL_REQUEST = 0x02  # client → server: uint32 service, call, encoding length, ...
TIMEOUT_S = 10.0
PUBLISH_INTERVAL_S = 0.05


@dataclass(frozen=True)
class MessageData:
    subscription_id: int
    timestamp_ns: int
    payload: bytes


class FoxgloveClient:
    """The client side of the Foxglove WebSocket protocol, as much as the tests need: every
    frame received is filed (server info, advertised channels, statuses, message data)."""

    def __init__(self, connection: ClientConnection) -> None:
        self.connection = connection
        self.server_info: dict[str, Any] | None = None
        self.channels: dict[str, dict[str, Any]] = {}
        self.statuses: list[dict[str, Any]] = []
        self.service_call_failures: list[dict[str, Any]] = []
        self.messages: queue.Queue[MessageData] = queue.Queue()

    def send(self, op: str, **fields: Any) -> None:
        self.connection.send(json.dumps({"op": op, **fields}))

    def wait_for(self, condition: Callable[[], bool], *, what: str) -> None:
        """Receive until ``condition()`` holds; fail after ``TIMEOUT_S``."""
        deadline = time.monotonic() + TIMEOUT_S
        while not condition():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"no {what} within {TIMEOUT_S} s; statuses {self.statuses}")
            self.receive(remaining)

    def receive(self, timeout_s: float) -> None:
        """File one frame, or return after ``timeout_s`` without one."""
        try:
            frame = self.connection.recv(timeout=timeout_s)
        except TimeoutError:
            return
        if isinstance(frame, bytes):
            assert frame[0] == MESSAGE_DATA, f"unexpected binary opcode {frame[0]:#x}"
            subscription_id, timestamp_ns = struct.unpack_from("<IQ", frame, 1)
            self.messages.put(MessageData(subscription_id, timestamp_ns, frame[13:]))
            return
        message = json.loads(frame)
        if message["op"] == "serverInfo":
            self.server_info = message
        elif message["op"] == "advertise":
            self.channels.update({channel["topic"]: channel for channel in message["channels"]})
        elif message["op"] == "unadvertise":
            gone = set(message["channelIds"])
            self.channels = {t: c for t, c in self.channels.items() if c["id"] not in gone}
        elif message["op"] == "status":
            self.statuses.append(message)
        elif message["op"] == "serviceCallFailure":
            self.service_call_failures.append(message)

    def channel(self, topic: str) -> dict[str, Any]:
        self.wait_for(lambda: topic in self.channels, what=f"advertised channel {topic}")
        return self.channels[topic]

    def subscribe(self, topic: str, subscription_id: int) -> None:
        channel_id = self.channel(topic)["id"]
        self.send("subscribe", subscriptions=[{"id": subscription_id, "channelId": channel_id}])

    def served(self, subscription_id: int) -> MessageData | None:
        """The next message of ``subscription_id`` received so far, if any."""
        while True:
            try:
                data = self.messages.get_nowait()
            except queue.Empty:
                return None
            if data.subscription_id == subscription_id:
                return data

    def status_naming(self, text: str) -> dict[str, Any]:
        self.wait_for(
            lambda: any(text in status["message"] for status in self.statuses),
            what=f"status naming {text!r}",
        )
        return next(status for status in self.statuses if text in status["message"])


def publish_until(
    client: FoxgloveClient,
    publisher: zenoh.Publisher,
    make: Callable[[int], Message],
    found: Callable[[], bool],
    *,
    what: str,
    first_seq: int = 0,
) -> dict[int, Message]:
    """Put ``make(seq)`` for seq = ``first_seq``, ... every ``PUBLISH_INTERVAL_S``, receiving in
    between, until ``found()``; return every message put, by seq. (Neither a subscription nor
    a Zenoh subscriber is acknowledged: the first puts may precede them.)"""
    sent: dict[int, Message] = {}
    deadline = time.monotonic() + TIMEOUT_S
    seq = first_seq
    while time.monotonic() < deadline:
        sent[seq] = message = make(seq)
        publisher.put(encode(message))
        seq += 1
        next_put = time.monotonic() + PUBLISH_INTERVAL_S
        while (remaining := next_put - time.monotonic()) > 0:
            client.receive(remaining)
            if found():
                return sent
    raise AssertionError(f"no {what} within {TIMEOUT_S} s while publishing")


def publish_until_served(
    client: FoxgloveClient,
    publisher: zenoh.Publisher,
    subscription_id: int,
    make: Callable[[int], Message],
    *,
    first_seq: int = 0,
) -> tuple[MessageData, dict[int, Message]]:
    """``publish_until`` a message of the subscription arrives; it, and what was put."""
    served: list[MessageData] = []

    def arrived() -> bool:
        data = client.served(subscription_id)
        if data is not None:
            served.append(data)
        return bool(served)

    sent = publish_until(
        client, publisher, make, arrived,
        what=f"message on subscription {subscription_id}", first_seq=first_seq,
    )  # fmt: skip
    return served[0], sent


def bridge_url(bridge: ServiceProcess) -> str:
    """The bridge logs its address before it declares presence (it was started on port 0)."""
    found = re.search(r"Foxglove WebSocket (ws://127\.0\.0\.1:\d+)", bridge.log())
    assert found is not None, f"the bridge logged no address:\n{bridge.log()}"
    return found.group(1)


@pytest.fixture
def bridge(start_service: StartService) -> ServiceProcess:
    return start_service(
        "foxglove_bridge", "foxglove_bridge", ["d1"], "--device", "d1", "--port", "0"
    )


@contextmanager
def foxglove_client(bridge: ServiceProcess) -> Iterator[FoxgloveClient]:
    """Connected to ``bridge``, its server info received."""
    with connect(bridge_url(bridge), subprotocols=[SUBPROTOCOL], open_timeout=TIMEOUT_S) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        client = FoxgloveClient(ws)
        client.wait_for(lambda: client.server_info is not None, what="serverInfo")
        yield client


@pytest.fixture
def foxglove(bridge: ServiceProcess) -> Iterator[FoxgloveClient]:
    with foxglove_client(bridge) as client:
        yield client


def joint_angle(seq: int) -> JointAngleSample:
    return JointAngleSample(device="d1", seq=seq, sensor_time_ns=seq * 10 * MS, joint_angle_rad=0.3)


@pytest.mark.parametrize(
    ("topic", "schema", "make"),
    [("intent", IntentMessage, intent_message), ("sensors/imu", JointAngleSample, joint_angle)],
)
def test_a_channel_carries_the_recordings_schema_and_serves_the_bus(
    foxglove: FoxgloveClient,
    session: zenoh.Session,
    topic: str,
    schema: type[Message],
    make: Callable[[int], Message],
) -> None:
    key = f"{keys.device_root('d1')}/{topic}"
    channel = foxglove.channel(key)
    assert channel["encoding"] == "json"
    assert channel["schemaEncoding"] == "jsonschema"
    assert channel["schemaName"] == schema_name(schema)
    advertised = json.loads(channel["schema"])
    assert advertised == json_schema(schema)

    foxglove.subscribe(key, subscription_id=7)
    publisher = session.declare_publisher(key)
    before_ns = time.time_ns()
    data, sent = publish_until_served(foxglove, publisher, 7, make)
    publisher.undeclare()  # type: ignore[no-untyped-call]  # stub lacks "-> None"

    document = json.loads(data.payload)
    jsonschema_rs.validator_for(advertised).validate(document)
    served = decode(schema, data.payload)
    assert served == sent[document["seq"]]
    assert before_ns <= data.timestamp_ns <= time.time_ns()  # the bridge's receive time


def test_what_a_client_publishes_reaches_nothing_and_the_bridge_keeps_serving(
    foxglove: FoxgloveClient, session: zenoh.Session, bridge: ServiceProcess
) -> None:
    assert foxglove.server_info is not None
    assert foxglove.server_info["capabilities"] == []  # no publishing, services, parameters
    on_bus: queue.Queue[str] = queue.Queue()
    everything = session.declare_subscriber(
        f"{keys.ROOT}/**", lambda sample: on_bus.put(str(sample.key_expr))
    )
    override = keys.override("d1")
    press = Override(device="d1", seq=1, pressed=True, wall_time_ns=time.time_ns())
    foxglove.send(
        "advertise",
        channels=[
            {"id": 3, "topic": override, "encoding": "json", "schemaName": schema_name(Override)}
        ],
    )
    foxglove.connection.send(bytes([CLIENT_MESSAGE_DATA]) + struct.pack("<I", 3) + encode(press))
    foxglove.send("getParameters", parameterNames=["thresholds"], id="get")
    foxglove.send("setParameters", parameters=[{"name": "thresholds", "value": 1}], id="set")
    call = struct.pack("<III", 1, 1, len(b"json")) + b"json" + b"{}"
    foxglove.connection.send(bytes([SERVICE_CALL_REQUEST]) + call)

    foxglove.status_naming("clientPublish")
    foxglove.wait_for(
        lambda: sum("parameters" in status["message"] for status in foxglove.statuses) == 2,
        what="both parameter requests refused",
    )
    foxglove.wait_for(lambda: bool(foxglove.service_call_failures), what="service call refused")

    # Still serving; and what the client sent would have reached the bus before this did.
    foxglove.subscribe(keys.intent("d1"), subscription_id=1)
    publisher = session.declare_publisher(keys.intent("d1"))
    publish_until_served(foxglove, publisher, 1, intent_message)
    publisher.undeclare()  # type: ignore[no-untyped-call]
    everything.undeclare()  # type: ignore[no-untyped-call]
    seen = set()
    while not on_bus.empty():
        seen.add(on_bus.get_nowait())
    assert seen == {keys.intent("d1")}, f"the bridge wrote to the bus: {seen}"
    assert bridge.process.poll() is None


def test_a_malformed_message_is_counted_and_skipped_and_the_bridge_keeps_serving(
    foxglove: FoxgloveClient, session: zenoh.Session, bridge: ServiceProcess
) -> None:
    key = keys.intent("d1")
    foxglove.subscribe(key, subscription_id=2)
    publisher = session.declare_publisher(key)
    _, sent = publish_until_served(foxglove, publisher, 2, intent_message)

    publisher.put(b"{not json")
    publisher.put(b'{"schema_version": 1, "device": "d1"}')
    publisher.put(encode(intent_message(max(sent) + 1, device="d2")))
    for reason in ("not_json", "missing_field", "unknown_device"):
        status = foxglove.status_naming(f"[{reason}, 1 so far]")
        assert status["level"] == 1  # a warning in the app's problems panel
        assert status["message"].startswith("d1: rejected intent message")

    data, _ = publish_until_served(foxglove, publisher, 2, intent_message, first_seq=max(sent) + 2)
    publisher.undeclare()  # type: ignore[no-untyped-call]
    assert decode(IntentMessage, data.payload).seq > max(sent)
    assert "[not_json, 1 so far]" in bridge.log()
    assert bridge.process.poll() is None


def test_a_wildcard_advertises_each_key_with_its_first_message(
    start_service: StartService, session: zenoh.Session
) -> None:
    bridge = start_service(
        "foxglove_bridge", "foxglove_bridge", ["d1"],
        "--device", "d1", "--key-expression", f"{keys.ROOT}/*/intent", "--port", "0",
    )  # fmt: skip
    with foxglove_client(bridge) as client:
        key = keys.intent("d2")  # a device the bridge was not told of: the wildcard names it
        publisher = session.declare_publisher(key)

        def d2_intent(seq: int) -> Message:
            return intent_message(seq, device="d2")

        advertised_by = publish_until(
            client, publisher, d2_intent, lambda: key in client.channels, what=f"channel {key}"
        )
        assert client.channels[key]["schemaName"] == schema_name(IntentMessage)
        assert set(client.channels) == {key}
        client.subscribe(key, subscription_id=4)
        data, sent = publish_until_served(client, publisher, 4, d2_intent, first_seq=1000)
        publisher.undeclare()  # type: ignore[no-untyped-call]
        # The bridge advertises a channel before it logs the message that named it; a loaded
        # host may run the subscription in between, so that first message may be served too.
        assert decode(IntentMessage, data.payload) in [*advertised_by.values(), *sent.values()]
