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
from orthosis_services.bus.entities import undeclare_quietly
from orthosis_services.bus.errors import InputRejectedError
from orthosis_services.bus.rejections import RejectionReporter, invalid_reason
from orthosis_services.bus.sequence import SequenceGuard

logger = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)

DEFAULT_MAX_PAYLOAD_BYTES = 1 << 20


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
    subscription: Subscription[Any]
    key: str
    payload: bytes
    received_ns: int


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

    def subscribe(
        self,
        key_expr: str,
        schema: type[M],
        handler: Callable[[Received[M]], None],
        **options: Unpack[SubscriptionOptions],
    ) -> Subscription[M]:
        """Declare a subscriber on ``key_expr``; ``handler`` gets each valid ``schema`` message."""
        subscription = self.mailbox(key_expr, schema, handler, **options)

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

    def _enqueue(self, subscription: Subscription[Any], key: str, payload: bytes) -> None:
        pending = _Pending(subscription, key, payload, self._clock_ns())
        try:
            self._queue.put_nowait((subscription.precedence, next(self._order), pending))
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
        subscription, key = pending.subscription, pending.key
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
