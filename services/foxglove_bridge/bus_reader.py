"""What the bridge reads off the bus: Zenoh subscribers on the served key expressions whose
callback only stamps and queues a sample (never waiting: a full queue drops and counts), and
``dispatch``, which validates the queued samples in the caller's thread and hands on the valid
ones. A payload that is too large, not its topic's schema, or of another device than its key's
is rejected, counted and reported, and skipped; so is a key of no known topic.

Why not the services' ``Inbox``: it reads a stream topic from the services' batches and holds
each stream to its sequence numbers, and one subscription has one schema. A monitor takes the
per-device copies (``MONITOR_COPY``) of whatever its key expressions name, with each key's
topic's schema, and shows a restarted source as it comes.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import TracebackType

import zenoh

from orthosis.errors import InvalidInputError
from orthosis.wire import keys
from orthosis.wire.messages import Message, decode
from orthosis.wire.topic_schemas import schema_of_topic
from orthosis_services.bus import RejectionReporter, topic_of
from orthosis_services.bus.entities import undeclare_quietly
from orthosis_services.bus.rejections import invalid_reason

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class BusMessage:
    """A validated message's wire bytes, where it arrived and when (wall clock)."""

    key: str
    schema: type[Message]
    payload: bytes
    received_wall_ns: int


@dataclass(frozen=True)
class _Sample:
    key: str
    payload: bytes
    received_wall_ns: int


class BusReader:
    """Subscribed from construction to ``close()`` (or the end of its ``with`` block)."""

    def __init__(
        self,
        session: zenoh.Session,
        key_expressions: Iterable[str],
        reporter: RejectionReporter,
        *,
        capacity: int,
        max_payload_bytes: int,
        wall_clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.reporter = reporter
        self._max_payload_bytes = max_payload_bytes
        self._clock_ns = wall_clock_ns
        self._queue: queue.Queue[_Sample] = queue.Queue(capacity)
        self._drops_lock = threading.Lock()
        self._drops: dict[str, int] = {}
        self._subscribers: list[zenoh.Subscriber[None]] = []
        try:
            for key_expression in key_expressions:
                self._subscribers.append(session.declare_subscriber(key_expression, self._sink))
        except BaseException:
            self.close()
            raise

    def _sink(self, sample: zenoh.Sample) -> None:
        # Runs on a Zenoh thread: stamp, copy the bytes out and queue, nothing else (a wait
        # here would stall Zenoh's reception of every key).
        if sample.kind != zenoh.SampleKind.PUT:
            return
        key = str(sample.key_expr)
        try:
            self._queue.put_nowait(_Sample(key, sample.payload.to_bytes(), self._clock_ns()))
        except queue.Full:
            with self._drops_lock:
                self._drops[key] = self._drops.get(key, 0) + 1

    def dispatch(
        self, timeout_s: float, handle: Callable[[BusMessage], None], *, max_batch: int = 256
    ) -> int:
        """Wait up to ``timeout_s`` for a sample, then validate what is queued (at most
        ``max_batch``) and ``handle`` each valid message; return how many samples were taken,
        rejected ones included."""
        taken = 0
        try:
            sample = self._queue.get(timeout=max(timeout_s, 0.0))
            while True:
                message = self._validated(sample)
                if message is not None:
                    handle(message)
                taken += 1
                if taken >= max_batch:
                    break
                sample = self._queue.get_nowait()
        except queue.Empty:
            pass
        self._report_drops()
        return taken

    def close(self) -> None:
        """Undeclare every subscriber (queued samples are dropped)."""
        for subscriber in self._subscribers:
            undeclare_quietly(subscriber)
        self._subscribers.clear()

    def __enter__(self) -> BusReader:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()

    def _validated(self, sample: _Sample) -> BusMessage | None:
        key, payload = sample.key, sample.payload
        topic, device = topic_of(key), _device_or_none(key)
        reject = self.reporter.reject
        schema = schema_of_topic(topic)
        if schema is None:
            reject(device, topic, "unknown_topic", f"no schema is known for key {key!r}")
            return None
        if len(payload) > self._max_payload_bytes:
            reject(
                device, topic, "too_large",
                f"payload of {len(payload)} bytes exceeds {self._max_payload_bytes}",
            )  # fmt: skip
            return None
        try:
            message = decode(schema, payload)
        except InvalidInputError as error:
            reject(device, topic, invalid_reason(schema, payload), str(error))
            return None
        if device is None or message.device != device:
            reject(
                device, topic, "unknown_device",
                f"message for device {message.device!r} arrived on {key!r}",
            )  # fmt: skip
            return None
        return BusMessage(key, schema, payload, sample.received_wall_ns)

    def _report_drops(self) -> None:
        if not self._drops:
            return
        with self._drops_lock:
            drops, self._drops = self._drops, {}
        for key, count in drops.items():
            self.reporter.reject(
                _device_or_none(key),
                topic_of(key),
                "bridge_queue_full",
                f"{count} sample(s) dropped: the bridge is not keeping up",
                count=count,
            )


def _device_or_none(key: str) -> str | None:
    try:
        return keys.device_of(key)
    except InvalidInputError:
        return None
