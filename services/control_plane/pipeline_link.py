"""The control plane's side of the bus: it watches presence, intents, motor commands, models
and events of every device; serves each device's stored config on the
``keys.config`` queryable (so a late starter gets it); publishes configs and models; and lets
a caller wait until inference confirms a change (its ``config_applied`` / ``model_adopted``
event, or an intent that already carries the new version)."""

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
    publish,
)
from orthosis_services.bus.channel_pump import ChannelPump
from orthosis_services.bus.entities import undeclare_quietly
from orthosis_services.bus.model_follower import fetch_announcements
from orthosis_services.control_plane.api_models import StreamItem
from orthosis_services.control_plane.device_status import DeviceStatusBoard, intent_name
from orthosis_services.control_plane.errors import (
    ChangeRejectedError,
    ControlPlaneError,
    ModelUnavailableError,
    NotAcknowledgedError,
    UnknownDeviceError,
)
from orthosis_services.control_plane.settings import ControlPlaneSettings
from orthosis_services.control_plane.store import Store
from orthosis_services.control_plane.stream_hub import StreamHub

logger = logging.getLogger(__name__)

SERVICE = "control_plane"
ACKNOWLEDGING_SERVICE = "inference"
MODEL_SERVERS = frozenset({"inference", "oracle"})
_JSON = zenoh.Encoding.APPLICATION_JSON

Observation = Event | IntentMessage
ModelListener = Callable[[ModelAnnouncement], None]


class Expectation:
    """Waits for the first observation of one device that ``outcome`` judges: True means
    confirmed, a string means refused for that reason, None means not yet."""

    def __init__(self, device: str, outcome: Callable[[Observation], bool | str | None]) -> None:
        self.device = device
        self._outcome = outcome
        self._done = threading.Event()
        self.refusal: str | None = None

    def observe(self, observation: Observation) -> None:
        if self._done.is_set():
            return
        verdict = self._outcome(observation)
        if isinstance(verdict, str):
            self.refusal = verdict
            self._done.set()
        elif verdict:
            self._done.set()

    def wait(self, timeout_s: float, what: str) -> None:
        """Return once confirmed; ``ChangeRejectedError`` or ``NotAcknowledgedError``."""
        if not self._done.wait(timeout_s):
            raise NotAcknowledgedError(
                f"{ACKNOWLEDGING_SERVICE} of device {self.device!r} did not confirm {what} "
                f"within {timeout_s:g} s (is it running?)"
            )
        if self.refusal is not None:
            raise ChangeRejectedError(f"{ACKNOWLEDGING_SERVICE} refused {what}: {self.refusal}")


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
        self._inbox = Inbox(session, self._reporter)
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

        def outcome(seen: Observation) -> bool | str | None:
            if isinstance(seen, IntentMessage):
                return seen.config_version >= version
            if seen.service != ACKNOWLEDGING_SERVICE:
                return None
            if seen.kind == "config_applied":
                applied = seen.details.get("config_version")
                return isinstance(applied, int) and applied >= version
            if seen.kind == "rejected" and seen.details.get("topic") == "config":
                return seen.text
            return None

        with self._expecting(config.device, outcome) as expectation:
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

        def outcome(seen: Observation) -> bool | str | None:
            # Not intents: they name a version, not which model of that version runs.
            if isinstance(seen, IntentMessage) or seen.service != ACKNOWLEDGING_SERVICE:
                return None
            if seen.kind == "model_adopted":
                adopted = seen.details.get("model_version")
                if not isinstance(adopted, int) or adopted < version:
                    return None
                if adopted == version and seen.details.get("fingerprint") == fingerprint:
                    return True
                return (
                    f"it adopted another model as version {adopted} first (an oracle update "
                    "announced meanwhile?), so the deployed model is not in force; try again"
                )
            if seen.kind == "rejected" and seen.details.get("topic") == "model":
                return seen.text
            return None

        with self._expecting(device, outcome) as expectation:
            publish(
                self.session, keys.model(device), announcement_of(model, device), Delivery.STATE
            )
            expectation.wait(timeout_s, f"model version {version}")
        return version

    # --- waiting ------------------------------------------------------------------------------

    @contextmanager
    def _expecting(
        self, device: str, outcome: Callable[[Observation], bool | str | None]
    ) -> Iterator[Expectation]:
        """Register before publishing, so a fast confirmation cannot be missed."""
        expectation = Expectation(device, outcome)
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
            except Exception:  # a bug in a handler must not end the thread: no ack would come
                logger.exception("%s: a bus message handler failed", SERVICE)

    def _on_event(self, received: Received[Event]) -> None:
        self.board.event(received.message)
        self._observe(received.device, received.message)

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
