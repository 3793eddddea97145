"""The control plane's side of the bus: it watches presence, intents, motor commands, models,
events and acknowledgements of every device; serves each device's stored config on the
``keys.config`` queryable (so a late starter gets it); publishes configs and models; and lets
a caller wait until inference confirms a change (its ``Acknowledgement``, or an intent that
already carries the new config version)."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import zenoh

from orthosis.errors import InvalidInputError
from orthosis.model.model_file import Model
from orthosis.model.model_lineage import announcement_of, model_fingerprint
from orthosis.wire import keys
from orthosis.wire.messages import (
    Acknowledgement,
    DeviceConfig,
    Event,
    IntentMessage,
    ModelAnnouncement,
    MotorCommandMessage,
    encode,
)
from orthosis_services.bus import (
    Delivery,
    EventPublisher,
    Inbox,
    Precedence,
    Received,
    RejectionReporter,
    UncheckedTopics,
    publish,
)
from orthosis_services.bus.channel_pump import ChannelPump
from orthosis_services.bus.entities import undeclare_quietly
from orthosis_services.bus.model_follower import fetch_announcements
from orthosis_services.control_plane.api_models import StreamItem
from orthosis_services.control_plane.confirmations import (
    Expectation,
    Judge,
    Observation,
    judge_config,
    judge_model,
)
from orthosis_services.control_plane.device_status import DeviceStatusBoard, intent_name
from orthosis_services.control_plane.errors import (
    ControlPlaneError,
    ModelUnavailableError,
    UnknownDeviceError,
)
from orthosis_services.control_plane.settings import ControlPlaneSettings
from orthosis_services.control_plane.store import Store
from orthosis_services.control_plane.stream_hub import StreamHub

logger = logging.getLogger(__name__)

SERVICE = "control_plane"
MODEL_SERVERS = frozenset({"inference", "oracle"})
_JSON = zenoh.Encoding.APPLICATION_JSON

ModelListener = Callable[[ModelAnnouncement], None]


class PipelineLink:
    """All Zenoh traffic of the control plane. ``start`` declares everything; ``close`` undoes
    it. Every public method is safe from any thread (request handlers run in a pool)."""

    def __init__(self, session: zenoh.Session, store: Store, settings: ControlPlaneSettings):
        self.session = session
        self.store = store
        self.settings = settings
        self.board = DeviceStatusBoard(settings.rate_window_s)
        self.hub = StreamHub()
        self._reporter = RejectionReporter(SERVICE, EventPublisher(session))
        # A motor command repeats its tick's seq when the bridge decides again between two
        # ticks (a watchdog hold, an override): not a duplicate, and the status must show it.
        self._inbox = Inbox(
            session, self._reporter, sequence=UncheckedTopics(frozenset({"motor/command"}))
        )
        # Acknowledgements have an inbox and a thread of their own: a full main inbox drops
        # samples, and no flood of intents or events may cost a waiting change its answer.
        self._ack_reporter = RejectionReporter(SERVICE, EventPublisher(session))
        self._ack_inbox = Inbox(session, self._ack_reporter)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._expectations: set[Expectation] = set()
        self._model_listeners: list[ModelListener] = []
        self._threads: list[threading.Thread] = []
        self._presence: ChannelPump[zenoh.Sample] | None = None
        self._queryable: zenoh.Queryable[zenoh.Handler[zenoh.Query]] | None = None

    # --- life ---------------------------------------------------------------------------------

    def start(self) -> None:
        urgent = Precedence.URGENT
        every = keys.ALL_DEVICES
        self._inbox.subscribe(f"{every}/events", Event, self._on_event, precedence=urgent)
        self._ack_inbox.subscribe(keys.ALL_ACKNOWLEDGEMENTS, Acknowledgement, self._on_ack)
        self._inbox.subscribe(
            f"{every}/model", ModelAnnouncement, self._on_model, precedence=urgent
        )
        self._inbox.subscribe(f"{every}/intent", IntentMessage, self._on_intent)
        self._inbox.subscribe(f"{every}/motor/command", MotorCommandMessage, self._on_motor)
        # Not oracle/status: another 100 Hz stream to decode (a third of this service's CPU)
        # for nothing the intents do not already carry (their oracle_updates).
        self._queryable = self.session.declare_queryable(
            f"{every}/config", zenoh.handlers.FifoChannel(64)
        )
        self._presence = ChannelPump(
            self.session.liveliness().declare_subscriber(
                keys.ALL_ALIVE, zenoh.handlers.FifoChannel(256), history=True
            ),
            self._on_presence,
            name="control-plane presence",
        )
        self._threads = [
            threading.Thread(target=self._work, name="control-plane bus", daemon=True),
            threading.Thread(
                target=self._work_acks, name="control-plane acknowledgements", daemon=True
            ),
            threading.Thread(target=self._serve_config, name="control-plane config", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._presence is not None:
            self._presence.close()
        if self._queryable is not None:
            undeclare_quietly(self._queryable)
        self._inbox.close()
        self._ack_inbox.close()
        for thread in self._threads:
            thread.join(5.0)

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def add_model_listener(self, listener: ModelListener) -> None:
        """Call ``listener`` (in the bus thread; keep it short) for every valid announcement."""
        self._model_listeners.append(listener)

    # --- devices ------------------------------------------------------------------------------

    def devices(self) -> list[str]:
        """Every device seen on the bus, configured in the settings or stored in the database."""
        return sorted(
            {*self.board.seen(), *self.settings.devices, *self.store.configured_devices()}
        )

    def check_device(self, device: str) -> str:
        """``device`` if known, else ``UnknownDeviceError`` (invalid ids are unknown too)."""
        if device not in self.devices():
            raise UnknownDeviceError(
                f"device {device[:80]!r} is unknown: no service serves it and nothing is stored "
                "for it"
            )
        return device

    # --- config -------------------------------------------------------------------------------

    def publish_config(self, config: DeviceConfig, timeout_s: float) -> None:
        """Publish ``config`` and wait until inference applied it (or a newer one)."""
        version = config.config_version
        with self._expecting(config.device, judge_config(version)) as expectation:
            publish(self.session, keys.config(config.device), config, Delivery.STATE)
            expectation.wait(timeout_s, f"config version {version}")

    def _serve_config(self) -> None:
        queryable = self._queryable
        assert queryable is not None
        try:
            for query in queryable.handler:
                with query:
                    self._answer_config(query)
        except zenoh.ZError:
            pass  # the queryable was undeclared

    def _answer_config(self, query: zenoh.Query) -> None:
        asked = query.key_expr
        for device in self.store.configured_devices():
            key = keys.config(device)
            if not asked.intersects(zenoh.KeyExpr(key)):
                continue
            config = self.store.config(device)
            if config is None:
                continue
            try:
                # No QoS arguments: zenoh 1.10 deprecates and ignores them on replies.
                query.reply(key, encode(config), encoding=_JSON)
            except zenoh.ZError as error:
                logger.warning("could not answer a config query on %s: %s", key, error)

    # --- models -------------------------------------------------------------------------------

    def current_announcement(self, device: str) -> ModelAnnouncement:
        """The newest model the device's services serve; ``ModelUnavailableError`` if none."""
        announcements = fetch_announcements(self.session, device, stop=self._stop, attempts=3)
        if not announcements:
            raise ModelUnavailableError(
                f"no service of device {device!r} answered with its model on {keys.model(device)}"
            )
        return max(announcements, key=lambda a: a.model_version)

    def deploy(self, device: str, model: Model, timeout_s: float) -> int:
        """Announce ``model`` (its version must exceed the running one's) and wait until
        inference adopted it; the version now in force. ``ChangeRejectedError`` when inference
        refused it or adopted another model of that version or a later one first (the oracle
        may announce its own update of the old model as the same next version meanwhile)."""
        version, fingerprint = model.version, model_fingerprint(model)
        with self._expecting(device, judge_model(version, fingerprint)) as expectation:
            publish(
                self.session, keys.model(device), announcement_of(model, device), Delivery.STATE
            )
            expectation.wait(timeout_s, f"model version {version}")
        return version

    # --- waiting ------------------------------------------------------------------------------

    @contextmanager
    def _expecting(self, device: str, judge: Judge) -> Iterator[Expectation]:
        """Register before publishing, so a fast confirmation cannot be missed."""
        expectation = Expectation(device, judge)
        with self._lock:
            self._expectations.add(expectation)
        try:
            yield expectation
        finally:
            with self._lock:
                self._expectations.discard(expectation)

    def _observe(self, device: str, observation: Observation) -> None:
        with self._lock:
            expectations = [e for e in self._expectations if e.device == device]
        for expectation in expectations:
            expectation.observe(observation)

    # --- the bus thread -----------------------------------------------------------------------

    def _work(self) -> None:
        while not self._stop.is_set():
            try:
                self._inbox.dispatch(0.05)
                self._reporter.flush()
            except Exception:  # a bug in a handler must not end the thread
                logger.exception("%s: a bus message handler failed", SERVICE)

    def _work_acks(self) -> None:
        while not self._stop.is_set():
            try:
                self._ack_inbox.dispatch(0.05)
                self._ack_reporter.flush()
            except Exception:  # a bug in a handler must not end the thread: no ack would come
                logger.exception("%s: an acknowledgement handler failed", SERVICE)

    def _on_ack(self, received: Received[Acknowledgement]) -> None:
        self.board.acknowledgement(received.message)
        self._observe(received.device, received.message)

    def _on_event(self, received: Received[Event]) -> None:
        self.board.event(received.message)

    def _on_model(self, received: Received[ModelAnnouncement]) -> None:
        announcement = received.message
        self.board.arrived(received.device, received.topic)
        self.board.model(received.device, announcement.model_version, announcement.oracle_updates)
        for listener in self._model_listeners:
            try:
                listener(announcement)
            except (ControlPlaneError, InvalidInputError) as error:
                logger.warning("%s: model version %d: %s", received.device,
                               announcement.model_version, error)  # fmt: skip
            except Exception:  # e.g. the database failing: the other listeners still run
                logger.exception("%s: model version %d: a model listener failed",
                                 received.device, announcement.model_version)  # fmt: skip

    def _on_intent(self, received: Received[IntentMessage]) -> None:
        message = received.message
        self.board.arrived(received.device, received.topic)
        self.board.intent(message)
        self._observe(received.device, message)
        if not self.hub.listened(received.device):
            return  # no item built 100 times a second for nobody
        self.hub.publish(
            received.device,
            StreamItem(
                tick=message.seq,
                sensor_time_ns=message.sensor_time_ns,
                probabilities=list(message.ensemble_probabilities),
                intent=intent_name(message.intent),
                motor_command=self.board.latest_motor_command(received.device),
                model_version=message.model_version,
                config_version=message.config_version,
            ),
        )

    def _on_motor(self, received: Received[MotorCommandMessage]) -> None:
        self.board.arrived(received.device, received.topic)
        self.board.motor_command(received.message)

    def _on_presence(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) != 4:
            return
        try:
            device = keys.check_device_id(parts[1])
        except InvalidInputError:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        self.board.presence(device, parts[3], alive=alive)
        if alive and parts[3] in MODEL_SERVERS:
            # The status shows the model version before any intent flows.
            threading.Thread(
                target=self._learn_model_version, args=(device,), name=f"model of {device}",
                daemon=True,
            ).start()  # fmt: skip

    def _learn_model_version(self, device: str) -> None:
        try:
            announcement = self.current_announcement(device)
        except ModelUnavailableError as error:
            logger.info("%s", error)
            return
        self.board.model(device, announcement.model_version, announcement.oracle_updates)
