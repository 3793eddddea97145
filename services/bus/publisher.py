"""Typed publishing of ``orthosis.wire.messages`` with an explicit delivery class per topic.

Why the classes are what they are (Zenoh's ``CongestionControl.DEFAULT`` is DROP, and with
BLOCK a slow subscriber stalls the publisher):

* The control path (sensors → features → intent → motor command) never uses BLOCK. Every
  service on it publishes with DROP, so a slow subscriber — typically the recorder, which
  subscribes to everything of a device with its own subscriber — loses samples at *its* end
  instead of stalling the sensor or the motor bridge. Samples on these topics are periodic:
  the next one supersedes a lost one, and the motor bridge's watchdog holds the motor if too
  many are missing. (In lockstep replay at most one tick is in flight, so nothing is dropped.)
* Rare, must-arrive messages (the emergency override, model announcements, config) use BLOCK:
  losing one is worse than the publisher waiting, and they are too rare to back anything up.
  Their publishers (a button, the control plane, the oracle) are not on the 100 Hz path.
* Events are best effort at the lowest priority: they must never compete with control.
* Acknowledgements (a service's answer to a config or model) are reliable and use BLOCK at
  the priority of the state they answer: a deployer waits for exactly one, so losing it turns
  a success into a timeout. They are as rare as the configs and models they answer (one
  each), so inference's worker, which sends them between ticks, seldom if ever waits.

Every class is ``Reliability.RELIABLE`` (retransmitted on a lossy link); what differs is what
happens when a queue is full. ``publish`` (a session put) is always reliable too.
"""

from __future__ import annotations

import logging
from enum import Enum, unique
from typing import Generic, NamedTuple, TypeVar

import zenoh

from orthosis.wire import keys
from orthosis.wire.messages import Event, Message, encode
from orthosis.wire.tick_batches import STREAM_OF_TOPIC
from orthosis_services.bus.entities import undeclare_quietly

logger = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)

_JSON = zenoh.Encoding.APPLICATION_JSON


class _QoS(NamedTuple):
    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool
    reliability: zenoh.Reliability = zenoh.Reliability.RELIABLE


@unique  # equal QoS tuples would silently alias two members
class Delivery(Enum):
    """How a topic's messages travel. Choose per topic; see the module docstring for why."""

    #: intent, motor/command: lossy, highest priority, unbatched (latency first).
    CONTROL_STREAM = _QoS(zenoh.CongestionControl.DROP, zenoh.Priority.REAL_TIME, True)
    #: sensors/*, features, learners, label, motor/state: lossy, above default priority.
    DATA_STREAM = _QoS(zenoh.CongestionControl.DROP, zenoh.Priority.DATA_HIGH, False)
    #: override: lossless (the publisher waits), highest priority, unbatched.
    COMMAND = _QoS(zenoh.CongestionControl.BLOCK, zenoh.Priority.REAL_TIME, True)
    #: model, config: lossless (the publisher waits), interactive priority.
    STATE = _QoS(zenoh.CongestionControl.BLOCK, zenoh.Priority.INTERACTIVE_HIGH, False)
    #: events: lossy, lowest priority.
    TELEMETRY = _QoS(zenoh.CongestionControl.DROP, zenoh.Priority.DATA_LOW, False)
    #: ack: lossless (the publisher waits), interactive priority, unbatched (someone waits).
    ACKNOWLEDGEMENT = _QoS(zenoh.CongestionControl.BLOCK, zenoh.Priority.INTERACTIVE_HIGH, True)
    #: a stream's per-device copy, for monitors: lossy, below the batches the services use.
    MONITOR_COPY = _QoS(zenoh.CongestionControl.DROP, zenoh.Priority.DATA, False)


class TypedPublisher(Generic[M]):
    """A declared Zenoh publisher on one key that only accepts messages of one schema.

    Use from your own threads, never from inside a Zenoh callback.
    """

    def __init__(
        self, session: zenoh.Session, key_expr: str, schema: type[M], delivery: Delivery
    ) -> None:
        if STREAM_OF_TOPIC.get(key_expr.split("/", 2)[-1]) is not None:
            # The services read streams in batches: a per-device put alone reaches monitors only.
            raise ValueError(f"{key_expr} is a stream topic: publish it with StreamPublisher")
        self.key_expr = key_expr
        self.schema = schema
        self.delivery = delivery
        self._publisher = declare_typed_publisher(session, key_expr, delivery)

    def put(self, message: M) -> None:
        if not isinstance(message, self.schema):
            raise TypeError(
                f"{self.key_expr} publishes {self.schema.__name__}, got {type(message).__name__}"
            )
        self._publisher.put(encode(message))

    @property
    def zenoh_publisher(self) -> zenoh.Publisher:
        """The underlying publisher, e.g. for a matching listener."""
        return self._publisher

    def close(self) -> None:
        undeclare_quietly(self._publisher)


def declare_typed_publisher(
    session: zenoh.Session, key_expr: str, delivery: Delivery
) -> zenoh.Publisher:
    """A Zenoh publisher of JSON on ``key_expr`` with the QoS of ``delivery``."""
    qos = delivery.value
    return session.declare_publisher(
        key_expr,
        encoding=_JSON,
        congestion_control=qos.congestion_control,
        priority=qos.priority,
        express=qos.express,
        reliability=qos.reliability,
    )


def publish(session: zenoh.Session, key_expr: str, message: Message, delivery: Delivery) -> None:
    """One-off typed put (for occasional messages; declare a ``TypedPublisher`` for streams)."""
    qos = delivery.value
    session.put(
        key_expr,
        encode(message),
        encoding=_JSON,
        congestion_control=qos.congestion_control,
        priority=qos.priority,
        express=qos.express,
    )


class EventPublisher:
    """Publishes ``Event``s on ``keys.events(event.device)``; usable as a ``RejectionReporter``
    sink. Never raises: an event that cannot be sent (session closing) is only logged."""

    def __init__(self, session: zenoh.Session) -> None:
        self._session = session

    def __call__(self, event: Event) -> None:
        try:
            publish(self._session, keys.events(event.device), event, Delivery.TELEMETRY)
        except zenoh.ZError as error:
            logger.warning("could not publish event %s (%s): %s", event.kind, event.text, error)
