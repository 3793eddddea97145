"""Publishing the pipeline's streams: each message on its own per-device key (for monitors)
and, collected per round, in one batch per stream for the other services
(``orthosis.wire.tick_batches``).

A ``BatchSink`` is one publishing service's collector; ``flush`` (at the end of each round:
after a dispatch, after a tick of every device) sends what was collected, one sample per
stream. A ``StreamPublisher`` is the typed publisher of one device's stream topic: it
encodes the message once and hands the same bytes to both paths. A per-device put that no
one subscribes to stops in Zenoh's routing (about a microsecond), so monitors cost nothing
until they subscribe.
"""

from __future__ import annotations

import threading
from typing import Generic, TypeVar

import zenoh

from orthosis.wire import keys
from orthosis.wire.messages import Message, encode
from orthosis.wire.tick_batches import STREAM_OF_TOPIC, BatchItem, encode_batch
from orthosis_services.bus.entities import undeclare_quietly
from orthosis_services.bus.publisher import Delivery, declare_typed_publisher

M = TypeVar("M", bound=Message)

# What the motor acts on (and the oracle status that gates each tick) travels first; the
# per-device copies travel below every batch: a monitor must never crowd out the pipeline.
_CONTROL_STREAMS = frozenset({"intent", "oracle", "motor"})


def stream_delivery(stream: str) -> Delivery:
    return Delivery.CONTROL_STREAM if stream in _CONTROL_STREAMS else Delivery.DATA_STREAM


class BatchSink:
    """What one service publishes per round, by stream; safe to share between threads."""

    def __init__(self, session: zenoh.Session, publisher: str) -> None:
        self._session = session
        self._publisher_name = publisher
        self._pending: dict[str, list[BatchItem]] = {}
        self._publishers: dict[str, zenoh.Publisher] = {}
        # Held while putting too: two threads flushing at once must not reorder one
        # device's messages on the wire.
        self._lock = threading.Lock()

    def add(self, stream: str, item: BatchItem) -> None:
        with self._lock:
            self._pending.setdefault(stream, []).append(item)

    def flush(self) -> None:
        """Send what was collected since the last flush, one batch per stream."""
        with self._lock:
            if not self._pending:
                return
            pending, self._pending = self._pending, {}
            for stream, items in pending.items():
                self._publisher(stream).put(encode_batch(items))

    def close(self) -> None:
        with self._lock:
            for publisher in self._publishers.values():
                undeclare_quietly(publisher)
            self._publishers.clear()

    def _publisher(self, stream: str) -> zenoh.Publisher:
        publisher = self._publishers.get(stream)
        if publisher is None:
            key = keys.batch(stream, self._publisher_name)
            publisher = declare_typed_publisher(self._session, key, stream_delivery(stream))
            self._publishers[stream] = publisher
        return publisher


class StreamPublisher(Generic[M]):
    """The publisher of one device's stream topic (``orthosis/<device>/<topic>``, the topic in
    ``STREAM_OF_TOPIC``): per-device put now, batched put at the sink's next flush."""

    def __init__(
        self, session: zenoh.Session, sink: BatchSink, key_expr: str, schema: type[M]
    ) -> None:
        device, _, topic = key_expr.removeprefix(keys.ROOT + "/").partition("/")
        stream = STREAM_OF_TOPIC.get(topic)
        if stream is None:
            raise ValueError(f"{key_expr} is no stream topic: publish it with TypedPublisher")
        self.key_expr = key_expr
        self.schema = schema
        self._device = keys.check_device_id(device)
        self._topic = topic
        self._stream = stream
        self._sink = sink
        self._publisher = declare_typed_publisher(session, key_expr, Delivery.MONITOR_COPY)

    def put(self, message: M) -> None:
        if not isinstance(message, self.schema):
            raise TypeError(
                f"{self.key_expr} publishes {self.schema.__name__}, got {type(message).__name__}"
            )
        payload = encode(message)
        self._publisher.put(payload)
        self._sink.add(self._stream, BatchItem(self._device, self._topic, payload))

    @property
    def zenoh_publisher(self) -> zenoh.Publisher:
        """The per-device publisher, e.g. for a matching listener."""
        return self._publisher

    @property
    def sink(self) -> BatchSink:
        return self._sink

    def close(self) -> None:
        undeclare_quietly(self._publisher)
