"""Typed subscriptions whose samples are decoded, validated and handled in the service's own
worker thread, with bad input rejected, counted, logged and reported — never crashing.

An ``Inbox`` merges any number of subscriptions into one bounded queue; the worker calls
``dispatch(timeout_s)``, which waits at most ``timeout_s`` (so a watchdog still runs on time)
and calls each subscription's handler with a ``Received`` message. Before a handler sees a
message the inbox has checked: payload size, schema (``orthosis.wire.messages.decode``), that the
message's ``device`` is the device of the key it arrived on, and — for messages with ``seq``
— that it is neither duplicated nor out of order per concrete key (``SequenceGuard``). A
message's ``seq`` is consumed only once its handler accepted it (returned without raising
``InputRejectedError``), so a corrected resend of a refused message is not a duplicate.

Samples reach the queue from a Zenoh callback that only enqueues (it calls no Zenoh API and
runs no handler): one thread wake-up less per sample than a channel drained by a thread of
ours (``ChannelPump``), which at 100 Hz through several services is most of the latency budget.

A subscription to a stream topic (``orthosis.wire.tick_batches.STREAM_OF_TOPIC``: sensors,
features, learners, intent, oracle status, motor) is not a Zenoh subscriber of its own: the
inbox subscribes once to every publisher's batches of that stream and hands each message of
a batch that a subscription's key expression names to it, checked exactly as if it had
arrived alone; messages of other devices are skipped unread. So one sample per stream and
round reaches the service, whatever the number of devices.

``Inbox.mailbox`` makes a subscription that only ``offer`` feeds (no Zenoh subscriber): for
replies to a query that must be handled differently from live samples of the same key.
"""

from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Generic, TypedDict, TypeVar, Unpack

import zenoh

from orthosis.errors import InvalidInputError
from orthosis.wire import keys
from orthosis.wire.messages import Message, decode
from orthosis.wire.tick_batches import STREAM_OF_TOPIC, decode_batch
from orthosis.wire.topic_schemas import TOPIC_SCHEMAS
from orthosis_services.bus.entities import undeclare_quietly
from orthosis_services.bus.errors import InputRejectedError
from orthosis_services.bus.rejections import RejectionReporter, invalid_reason
from orthosis_services.bus.sequence import SequenceGuard

logger = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)

DEFAULT_MAX_PAYLOAD_BYTES = 1 << 20
_KNOWN_TOPICS = tuple(TOPIC_SCHEMAS)
# Keys routed once are remembered; a flood of made-up device ids must not grow the memory.
_MAX_ROUTED_KEYS = 4096


class Precedence(IntEnum):
    """Order of handling when several samples wait: URGENT ones (override, model) first."""

    URGENT = 0
    NORMAL = 1


class SubscriptionOptions(TypedDict, total=False):
    precedence: Precedence
    max_payload_bytes: int


@dataclass(frozen=True)
class Received(Generic[M]):
    """A validated message and where and when it arrived."""

    key: str  # the concrete key, e.g. "orthosis/d1/intent"
    topic: str  # the key below the device, e.g. "intent" or "sensors/emg"
    device: str
    message: M
    received_ns: int  # monotonic clock when the Zenoh callback enqueued it


def topic_of(key: str) -> str:
    """``orthosis/<device>/<topic...>`` → ``<topic...>`` (the whole key if it has no device)."""
    parts = key.split("/", 2)
    return parts[2] if len(parts) == 3 and parts[0] == keys.ROOT else key


@dataclass(frozen=True)
class _Pending:
    subscription: Subscription[Any] | None  # None: a batch of a stream, routed when handled
    key: str
    payload: bytes
    received_ns: int


@dataclass(frozen=True)
class _StreamRoute:
    """A subscription to stream topics: one device (or ``*``), the topics its key names."""

    device: str
    topics: frozenset[str]
    subscription: Subscription[Any]


def stream_of_subscription(key_expr: str) -> str | None:
    """The stream whose batches carry what ``key_expr`` names, or None when it names no stream
    topic; ``ValueError`` when it names stream topics and others, or several streams."""
    parts = key_expr.split("/", 2)
    if len(parts) != 3 or parts[0] != keys.ROOT or parts[1].startswith("@"):
        return None
    pattern = zenoh.KeyExpr(parts[2])
    named = [topic for topic in _KNOWN_TOPICS if pattern.intersects(zenoh.KeyExpr(topic))]
    streams = {STREAM_OF_TOPIC.get(topic) for topic in named}
    if not named or streams == {None}:
        return None
    if len(streams) != 1:
        raise ValueError(
            f"{key_expr} names topics of several streams or stream and other topics: "
            "subscribe to each separately"
        )
    stream = streams.pop()
    assert stream is not None
    return stream


class Subscription(Generic[M]):
    """One key expression, its schema and its handler. Created by ``Inbox.subscribe``."""

    def __init__(
        self,
        inbox: Inbox,
        key_expr: str,
        schema: type[M],
        handler: Callable[[Received[M]], None],
        precedence: Precedence,
        max_payload_bytes: int,
    ) -> None:
        self.key_expr = key_expr
        self.schema = schema
        self.handler = handler
        self.precedence = precedence
        self.max_payload_bytes = max_payload_bytes
        self._inbox = inbox

    def offer(self, key: str, payload: bytes) -> None:
        """Enqueue a payload as if it had arrived on ``key`` (e.g. a reply to a start-up query).
        Safe from any thread except a Zenoh callback."""
        self._inbox._enqueue(self, key, payload)


class Inbox:
    """Subscriptions of one service, handled in the thread that calls ``dispatch``."""

    def __init__(
        self,
        session: zenoh.Session,
        rejections: RejectionReporter,
        *,
        sequence: SequenceGuard | None = None,
        capacity: int = 4096,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.rejections = rejections
        self.sequence = sequence if sequence is not None else SequenceGuard()
        self._session = session
        self._queue: queue.PriorityQueue[tuple[int, int, _Pending]] = queue.PriorityQueue(capacity)
        self._clock_ns = clock_ns
        self._order = itertools.count()
        self._subscribers: list[zenoh.Subscriber[None]] = []
        self._overflow_lock = threading.Lock()
        self._overflow: dict[str, int] = {}
        self._stream_routes: list[_StreamRoute] = []
        self._routes_of_key: dict[str, list[Subscription[Any]]] = {}
        self._streams: set[str] = set()

    def subscribe(
        self,
        key_expr: str,
        schema: type[M],
        handler: Callable[[Received[M]], None],
        **options: Unpack[SubscriptionOptions],
    ) -> Subscription[M]:
        """Declare a subscriber on ``key_expr``; ``handler`` gets each valid ``schema`` message."""
        subscription = self.mailbox(key_expr, schema, handler, **options)
        stream = stream_of_subscription(key_expr)
        if stream is not None:
            self._route_stream(stream, key_expr, subscription)
            return subscription

        def sink(sample: zenoh.Sample) -> None:
            # Runs on a Zenoh thread: copy the bytes out and enqueue, nothing else.
            if sample.kind == zenoh.SampleKind.PUT:
                self._enqueue(subscription, str(sample.key_expr), sample.payload.to_bytes())

        self._subscribers.append(self._session.declare_subscriber(key_expr, sink))
        return subscription

    def mailbox(
        self,
        key_expr: str,
        schema: type[M],
        handler: Callable[[Received[M]], None],
        *,
        precedence: Precedence = Precedence.NORMAL,
        max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
    ) -> Subscription[M]:
        """A subscription that nothing on the bus feeds: only its ``offer``, e.g. with the
        replies to a query on ``key_expr``. They are validated and handled in the worker thread
        like samples, but by ``handler`` (a reply can be older than a sample handled since)."""
        return Subscription(self, key_expr, schema, handler, precedence, max_payload_bytes)

    def _route_stream(self, stream: str, key_expr: str, subscription: Subscription[Any]) -> None:
        device, _, pattern = key_expr.removeprefix(keys.ROOT + "/").partition("/")
        topic_pattern = zenoh.KeyExpr(pattern)
        topics = frozenset(
            topic
            for topic, of in STREAM_OF_TOPIC.items()
            if of == stream and topic_pattern.intersects(zenoh.KeyExpr(topic))
        )
        self._stream_routes.append(_StreamRoute(device, topics, subscription))
        self._routes_of_key.clear()
        if stream in self._streams:
            return
        self._streams.add(stream)

        def sink(sample: zenoh.Sample) -> None:
            # Runs on a Zenoh thread: as for a single sample, copy and enqueue only.
            if sample.kind == zenoh.SampleKind.PUT:
                self._enqueue(None, str(sample.key_expr), sample.payload.to_bytes())

        self._subscribers.append(self._session.declare_subscriber(keys.batches(stream), sink))

    def _subscriptions_of(self, key: str, device: str, topic: str) -> list[Subscription[Any]]:
        routed = self._routes_of_key.get(key)
        if routed is None:
            routed = [
                route.subscription
                for route in self._stream_routes
                if route.device in ("*", device) and topic in route.topics
            ]
            if len(self._routes_of_key) < _MAX_ROUTED_KEYS:
                self._routes_of_key[key] = routed
        return routed

    def dispatch(self, timeout_s: float, *, max_batch: int = 256) -> int:
        """Wait up to ``timeout_s`` for input, then handle what is queued (at most
        ``max_batch``); return how many samples were handled, rejected ones included."""
        handled = 0
        try:
            _, _, pending = self._queue.get(timeout=max(timeout_s, 0.0))
            while True:
                self._handle(pending)
                handled += 1
                if handled >= max_batch:
                    break
                _, _, pending = self._queue.get_nowait()
        except queue.Empty:
            pass
        self._report_overflow()
        return handled

    def close(self) -> None:
        """Undeclare every subscriber (queued samples are dropped)."""
        for subscriber in self._subscribers:
            undeclare_quietly(subscriber)
        self._subscribers.clear()

    def __enter__(self) -> Inbox:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _enqueue(self, subscription: Subscription[Any] | None, key: str, payload: bytes) -> None:
        pending = _Pending(subscription, key, payload, self._clock_ns())
        precedence = Precedence.NORMAL if subscription is None else subscription.precedence
        try:
            self._queue.put_nowait((precedence, next(self._order), pending))
        except queue.Full:
            # Never block a Zenoh callback: it would stall Zenoh's reception for every key.
            with self._overflow_lock:
                self._overflow[key] = self._overflow.get(key, 0) + 1

    def _report_overflow(self) -> None:
        if not self._overflow:
            return
        with self._overflow_lock:
            overflow, self._overflow = self._overflow, {}
        for key, count in overflow.items():
            self.rejections.reject(
                _device_or_none(key),
                topic_of(key),
                "inbox_full",
                f"{count} sample(s) dropped: the service is not keeping up",
                count=count,
            )

    def _handle(self, pending: _Pending) -> None:
        if pending.subscription is None:
            self._handle_batch(pending)
        else:
            self._handle_one(pending.subscription, pending)

    def _handle_batch(self, pending: _Pending) -> None:
        """Each message of a batch that a subscription names, as if it had arrived alone."""
        try:
            items = decode_batch(pending.payload)
        except InvalidInputError as error:
            self.rejections.reject(None, topic_of(pending.key), "malformed_batch", str(error))
            return
        for item in items:
            key = f"{keys.ROOT}/{item.device}/{item.topic}"
            for subscription in self._subscriptions_of(key, item.device, item.topic):
                self._handle_one(
                    subscription, _Pending(subscription, key, item.payload, pending.received_ns)
                )

    def _handle_one(self, subscription: Subscription[Any], pending: _Pending) -> None:
        key = pending.key
        topic, device = topic_of(key), _device_or_none(key)
        reject = self.rejections.reject
        if len(pending.payload) > subscription.max_payload_bytes:
            reject(
                device, topic, "too_large",
                f"payload of {len(pending.payload)} bytes exceeds {subscription.max_payload_bytes}",
            )  # fmt: skip
            return
        try:
            message = decode(subscription.schema, pending.payload)
        except InvalidInputError as error:
            reason = invalid_reason(subscription.schema, pending.payload)
            reject(device, topic, reason, str(error))
            return
        sensor_time_ns: int | None = getattr(message, "sensor_time_ns", None)
        if device is None or message.device != device:
            reject(
                device, topic, "unknown_device",
                f"message for device {message.device!r} arrived on {key!r}",
                sensor_time_ns=sensor_time_ns,
            )  # fmt: skip
            return
        seq: int | None = getattr(message, "seq", None)
        if seq is not None:
            violation = self.sequence.check(key, seq, sensor_time_ns, pending.received_ns)
            if violation is not None:
                reject(
                    device, topic, violation.reason, violation.text, sensor_time_ns=sensor_time_ns
                )
                return
        try:
            subscription.handler(Received(key, topic, device, message, pending.received_ns))
        except InputRejectedError as rejected:
            reject(device, topic, rejected.reason, rejected.text, sensor_time_ns=sensor_time_ns)
            return
        if seq is not None:
            self.sequence.commit(key, seq, sensor_time_ns, pending.received_ns)


def _device_or_none(key: str) -> str | None:
    try:
        return keys.device_of(key)
    except InvalidInputError:
        return None
