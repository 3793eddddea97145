"""Batches: the per-device stream messages one service publishes in one round, for every
device it serves, travelling as one Zenoh sample between the pipeline's services.

Why: a Python subscriber pays for every sample it receives (a wake-up, the GIL, a callback)
far more than for the bytes in it, and at 100 Hz per device that cost, not the arithmetic,
capped a host at four devices. The services exchange each stream as one batch per round
(a tick of every device at once) on ``keys.batch(stream, publisher)``; every message still
goes out on its own per-device key too, so a monitor subscribes to exactly what it did
before, and a put nobody subscribes to costs about a microsecond.

Format, version 1 (UTF-8 text, lines separated by ``\\n``)::

    orthosis-batch/1
    <device>\\t<topic>\\t<the message's JSON, exactly as on orthosis/<device>/<topic>>
    ...

Device ids cannot hold a tab or a newline (``keys.check_device_id``), topics are ours, and
our JSON holds neither (control characters inside strings are escaped). ``decode_batch``
checks the header and each line's shape; the messages themselves are validated by whoever
uses them, against their topic's schema, exactly as when they arrive alone.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import MappingProxyType

from orthosis.errors import InvalidInputError
from orthosis.wire.keys import check_device_id

BATCH_FORMAT = b"orthosis-batch/1"
_SEPARATOR = b"\t"

# Which stream each batched topic travels in: one batch per stream and round. The groups
# follow who consumes what, so that no service receives batches it has no use for.
STREAM_OF_TOPIC: Mapping[str, str] = MappingProxyType(
    {
        "sensors/emg": "sensors",
        "sensors/imu": "sensors",
        "sensors/pressure": "sensors",
        "sensors/motor": "sensors",
        "label": "sensors",
        "simulation/true_intent": "sensors",
        "features": "features",
        "learners": "learners",
        "intent": "intent",
        "oracle/status": "oracle",
        "motor/command": "motor",
        "motor/state": "motor",
    }
)
STREAMS: tuple[str, ...] = tuple(dict.fromkeys(STREAM_OF_TOPIC.values()))


def topics_of_stream(stream: str) -> tuple[str, ...]:
    return tuple(topic for topic, of in STREAM_OF_TOPIC.items() if of == stream)


@dataclass(frozen=True)
class BatchItem:
    """One message of a batch: what would have arrived alone on ``orthosis/<device>/<topic>``."""

    device: str
    topic: str
    payload: bytes


def encode_batch(items: Iterable[BatchItem]) -> bytes:
    lines = [BATCH_FORMAT]
    for item in items:
        if b"\n" in item.payload:
            raise ValueError(f"a batched payload of {item.device}/{item.topic} has a newline")
        lines.append(b"%s\t%s\t%s" % (item.device.encode(), item.topic.encode(), item.payload))
    return b"\n".join(lines)


def decode_batch(payload: bytes) -> list[BatchItem]:
    """The items of a batch, in order; ``InvalidInputError`` naming the first fault."""
    lines = payload.split(b"\n")
    if lines[0] != BATCH_FORMAT:
        shown = lines[0][:40].decode(errors="replace")
        raise InvalidInputError(
            f"batch: the first line must be {BATCH_FORMAT.decode()!r}, got {shown!r}"
        )
    items = []
    for number, line in enumerate(lines[1:], start=2):
        parts = line.split(_SEPARATOR, 2)
        if len(parts) != 3 or not parts[0] or not parts[1]:
            raise InvalidInputError(
                f"batch: line {number} is not <device> TAB <topic> TAB <message>"
            )
        try:
            device, topic = parts[0].decode("ascii"), parts[1].decode("ascii")
        except UnicodeDecodeError:
            raise InvalidInputError(
                f"batch: line {number}: the device and topic must be ASCII"
            ) from None
        # The item becomes the key orthosis/<device>/<topic>: a device "d1/x" would make it
        # a key of d1 outside every per-key sequence check, "*" one of no device at all.
        try:
            check_device_id(device)
        except InvalidInputError as error:
            raise InvalidInputError(f"batch: line {number}: {error}") from None
        items.append(BatchItem(device, topic, parts[2]))
    return items
