"""The life of a service that serves devices with one worker thread: events and rejection
reports, one inbox, one object per device, start-up queries, presence once ready, then the
dispatch loop until ``stop`` — the same for every such service, with hooks for what differs.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

import zenoh

from orthosis.wire import keys
from orthosis.wire.messages import DeviceConfig, Message
from orthosis_services.bus.model_follower import ModelFollower, ModelHandler
from orthosis_services.bus.notice import DeviceEvents
from orthosis_services.bus.presence import Presence
from orthosis_services.bus.publisher import EventPublisher
from orthosis_services.bus.query import query_into
from orthosis_services.bus.rejections import RejectionReporter
from orthosis_services.bus.sequence import SequenceGuard
from orthosis_services.bus.stream_publisher import BatchSink, StreamPublisher
from orthosis_services.bus.systemd_notify import LIVENESS
from orthosis_services.bus.typed_subscriber import Inbox, Subscription

logger = logging.getLogger(__name__)

IDLE_WAKE_S = 0.05  # with nothing to wait for, wake this often to flush rejection reports


class DeviceUnit(Protocol):
    """What a service holds for one device; ``close`` undeclares its publishers."""

    @property
    def device(self) -> str: ...

    def close(self) -> None: ...


U = TypeVar("U", bound=DeviceUnit)
M = TypeVar("M", bound=Message)


@dataclass
class DeviceContext:
    """What a device's object is built from; background work started here is joined when the
    service stops."""

    session: zenoh.Session
    service: str
    inbox: Inbox
    reporter: RejectionReporter
    stop: threading.Event
    publish_event: EventPublisher
    batches: BatchSink  # the service's stream publishers collect here; sent after each round
    _followers: list[ModelFollower] = field(default_factory=list)
    _threads: list[threading.Thread] = field(default_factory=list)

    def stream_publisher(self, key_expr: str, schema: type[M]) -> StreamPublisher[M]:
        return StreamPublisher(self.session, self.batches, key_expr, schema)

    def events(self, device: str) -> DeviceEvents:
        return DeviceEvents(self.service, device, self.publish_event)

    def follow_model(self, device: str, handler: ModelHandler) -> ModelFollower:
        follower = ModelFollower(self.session, self.inbox, device, handler, stop=self.stop)
        self._followers.append(follower)
        return follower

    def query_config(self, device: str, configs: Subscription[DeviceConfig]) -> None:
        """Ask a config queryable (the control plane) for the current config, in the
        background; the reply is handled like a published config."""
        thread = threading.Thread(
            target=query_into,
            args=(self.session, keys.config(device), configs),
            kwargs={"stop": self.stop, "attempts": 3, "retry_interval_s": 0.2},
            name=f"config query {device}",
            daemon=True,
        )
        thread.start()
        self._threads.append(thread)

    def join(self) -> None:
        for thread in self._threads:
            thread.join()
        for follower in self._followers:
            follower.join()


def _no_start(_context: DeviceContext, _units: Sequence[DeviceUnit]) -> None:
    pass


def _no_step(_units: Sequence[DeviceUnit]) -> None:
    pass


def _idle_wake(_units: Sequence[DeviceUnit]) -> float:
    return IDLE_WAKE_S


class RunnerSettings(Protocol):
    """The settings fields every per-device service has."""

    @property
    def devices(self) -> Sequence[str]: ...

    @property
    def event_interval_s(self) -> float: ...

    @property
    def resync_after_s(self) -> float: ...


def serve_devices(
    session: zenoh.Session,
    stop: threading.Event,
    service: str,
    settings: RunnerSettings,
    open_device: Callable[[DeviceContext, str], U],
    *,
    sequence: SequenceGuard | None = None,
    start: Callable[[DeviceContext, Sequence[U]], None] = _no_start,
    wake_s: Callable[[Sequence[U]], float] = _idle_wake,
    step: Callable[[Sequence[U]], None] = _no_step,
) -> None:
    """Run ``service`` for ``settings.devices`` in this thread until ``stop`` is set.

    Hooks: ``open_device`` builds a device's object and subscribes its inputs (in device
    order); ``start`` runs once every device is subscribed, before the service is announced
    ready (start-up queries whose answer must be in force first); ``wake_s`` says how long
    the next dispatch may wait; ``step`` runs after every dispatch, and then the round's
    stream messages go out in batches. ``sequence`` checks each
    stream's ``seq`` (default: resynchronised after ``settings.resync_after_s`` of silence).
    """
    if sequence is None:
        sequence = SequenceGuard(resync_after_s=settings.resync_after_s)
    devices = list(settings.devices)
    publish_event = EventPublisher(session)
    reporter = RejectionReporter(service, publish_event, min_interval_s=settings.event_interval_s)
    with contextlib.ExitStack() as stack:
        inbox = stack.enter_context(Inbox(session, reporter, sequence=sequence))
        batches = BatchSink(session, service)
        stack.callback(batches.close)
        context = DeviceContext(session, service, inbox, reporter, stop, publish_event, batches)
        units: list[U] = []
        for device in devices:
            unit = open_device(context, device)
            stack.callback(unit.close)
            units.append(unit)
        start(context, units)
        stack.enter_context(Presence(session, service, devices))
        LIVENESS.serving()
        logger.info("%s ready for devices %s", service, ", ".join(devices))
        while not stop.is_set():
            inbox.dispatch(wake_s(units))
            step(units)
            # One round: everything its messages caused leaves together, a batch per stream.
            batches.flush()
            reporter.flush()
            # The thread that handles every message turned: systemd's watchdog ping may go.
            LIVENESS.beat()
        context.join()
