"""The motor bridge: intents in, motor commands out, safety first, one state per device.

Per device it subscribes to ``intent``, ``override``, ``model``, ``features`` (the sensor
clock of the sensor-time watchdog) and ``calibration/motor`` (a running calibration),
drives a ``MotorDriver`` as ``MotorSafety`` decides, and
publishes a ``MotorCommandMessage`` per processed intent and per safety action, a
``MotorState`` at ``state_rate_hz`` and ``Event``s. All of it runs in the thread calling
``serve``; devices share nothing but the session. With ``query_model`` it asks the model
queryables for the versions they run at start-up, and again when an intent of a version not
announced yet arrives (``ModelVersionQuery``).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable

import zenoh

from orthosis.wire import keys
from orthosis.wire.messages import (
    CalibrationMotorCommand,
    Event,
    FeatureVector,
    IntentMessage,
    ModelAnnouncement,
    MotorCommandMessage,
    MotorState,
    Override,
)
from orthosis_services.bus import (
    Delivery,
    EventPublisher,
    Inbox,
    InputRejectedError,
    Precedence,
    Presence,
    Received,
    RejectionReporter,
    SequenceGuard,
    Subscription,
    TypedPublisher,
)
from orthosis_services.motor_bridge.model_query import ModelVersionQuery
from orthosis_services.motor_bridge.motor_driver import MotorDriver, SimulatedMotor
from orthosis_services.motor_bridge.safety import (
    MotionLimits,
    MotorSafety,
    Outcome,
    SafetySettings,
)
from orthosis_services.motor_bridge.settings import MotorBridgeSettings

logger = logging.getLogger(__name__)

SERVICE = "motor_bridge"

# At start-up the other services may come up after the bridge: keep asking for ~5 s.
STARTUP_QUERY_ATTEMPTS, STARTUP_QUERY_RETRY_S = 10, 0.5
# While intents are held the version exists already (inference serves what it runs).
HELD_QUERY_ATTEMPTS, HELD_QUERY_RETRY_S = 3, 0.05

DriverFactory = Callable[[str, int], MotorDriver]
"""Makes the driver of a device, given the device id and the bridge's clock at start (ns)."""


def simulated_driver(_device: str, start_ns: int) -> MotorDriver:
    return SimulatedMotor(start_ns=start_ns)


class DeviceBridge:
    """Everything of one device: its safety state, its driver and its publishers."""

    def __init__(
        self,
        session: zenoh.Session,
        device: str,
        safety: MotorSafety,
        driver: MotorDriver,
        publish_event: Callable[[Event], None],
        reporter: RejectionReporter,
        clock_ns: Callable[[], int],
    ) -> None:
        self.device = device
        self.safety = safety
        self.driver = driver
        self.model_query: ModelVersionQuery | None = None  # set when the bridge may query
        self._reporter = reporter
        self._publish_event = publish_event
        self._clock_ns = clock_ns
        self._commands = TypedPublisher(
            session, keys.motor_command(device), MotorCommandMessage, Delivery.CONTROL_STREAM
        )
        self._states = TypedPublisher(
            session, keys.motor_state(device), MotorState, Delivery.DATA_STREAM
        )
        self._state_seq = 0
        driver.hold()  # held until the first fresh intent

    def close(self) -> None:
        self._commands.close()
        self._states.close()

    def on_intent(self, received: Received[IntentMessage]) -> None:
        outcome = self.safety.intent(
            received.message, received_ns=received.received_ns, now_ns=self._clock_ns()
        )
        if outcome.rejection is not None:
            # Raised, not reported here: the inbox then does not consume the intent's seq.
            raise InputRejectedError(outcome.rejection.reason, outcome.rejection.text)
        self._apply(outcome)
        if outcome.held and self.safety.held_intents == 1 and self.model_query is not None:
            # The announcement may have been lost (a full inbox drops it): ask for the version.
            self.model_query.start(
                attempts=HELD_QUERY_ATTEMPTS, retry_interval_s=HELD_QUERY_RETRY_S
            )

    def on_override(self, received: Received[Override]) -> None:
        self._apply(self.safety.override(received.message))

    def on_model(self, received: Received[ModelAnnouncement]) -> None:
        """An announcement on ``keys.model``."""
        self._apply_all(self.safety.model(received.message.model_version, now_ns=self._clock_ns()))

    def on_model_reply(self, received: Received[ModelAnnouncement]) -> None:
        """A queryable's reply: what it runs, possibly older than an announcement since."""
        version = received.message.model_version
        self._apply_all(self.safety.model_reported(version, now_ns=self._clock_ns()))

    def on_calibration(self, received: Received[CalibrationMotorCommand]) -> None:
        """The protocol's motor command while a calibration runs (see ``safety``)."""
        self._apply(self.safety.calibration(received.message, received_ns=received.received_ns))

    def on_features(self, received: Received[FeatureVector]) -> None:
        self._apply(self.safety.features(received.message.sensor_time_ns))

    def step(self, now_ns: int) -> None:
        """Advance the motor, check its reading and the wall-time watchdog."""
        self.driver.update(now_ns)
        self._apply(self.safety.reading(self.driver.read()))
        self._apply_all(self.safety.tick(now_ns))

    def publish_state(self) -> None:
        reading = self.driver.read()
        behaviour = self.safety.behaviour
        self._states.put(
            MotorState(
                device=self.device,
                seq=self._state_seq,
                sensor_time_ns=self.safety.sensor_time_ns,
                position_counts=reading.position_counts,
                velocity_counts_per_s=reading.velocity_counts_per_s,
                command=behaviour.command,
                holding=behaviour.hold,
                override_pressed=self.safety.override_pressed,
                wall_time_ns=time.time_ns(),
            )
        )
        self._state_seq += 1

    def _apply_all(self, outcomes: tuple[Outcome, ...]) -> None:
        for outcome in outcomes:
            self._apply(outcome)

    def _apply(self, outcome: Outcome) -> None:
        rejection = outcome.rejection
        if rejection is not None:  # of a held intent: no inbox handler to raise into
            self._reporter.reject(
                self.device, "intent", rejection.reason, rejection.text,
                sensor_time_ns=rejection.sensor_time_ns,
            )  # fmt: skip
        decision = outcome.decision
        if decision is not None:
            behaviour = decision.behaviour
            self.driver.update(self._clock_ns())  # the change takes effect from now, not before
            if behaviour.hold:
                self.driver.hold()
            else:
                self.driver.command(behaviour.command)
            self._commands.put(
                MotorCommandMessage(
                    device=self.device,
                    seq=decision.seq,
                    sensor_time_ns=decision.sensor_time_ns,
                    command=behaviour.command,
                    source=behaviour.source,
                    model_version=decision.model_version,
                )
            )
        for event in outcome.events:
            log = logger.warning if event.severity != "info" else logger.info
            log("%s: %s: %s", self.device, event.kind, event.text)
            self._publish_event(
                Event(
                    device=self.device,
                    service=SERVICE,
                    kind=event.kind,
                    severity=event.severity,
                    text=event.text,
                    wall_time_ns=time.time_ns(),
                    sensor_time_ns=self.safety.sensor_time_ns or None,
                    details=dict(event.details),
                )
            )


class MotorBridge:
    """The service. Receives an open session; ``serve`` runs until ``stop`` is set.

    ``driver_factory`` is the injection point for real motor drivers (default: simulated).
    """

    def __init__(
        self,
        session: zenoh.Session,
        settings: MotorBridgeSettings,
        *,
        driver_factory: DriverFactory = simulated_driver,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self._session = session
        self._settings = settings
        self._driver_factory = driver_factory
        self._clock_ns = clock_ns

    def serve(self, stop: threading.Event) -> None:
        settings = self._settings
        publish_event = EventPublisher(self._session)
        reporter = RejectionReporter(
            SERVICE, publish_event, min_interval_s=settings.event_interval_s
        )
        with contextlib.ExitStack() as stack:
            inbox = stack.enter_context(
                Inbox(
                    self._session,
                    reporter,
                    sequence=SequenceGuard(resync_after_s=settings.resync_after_s),
                )
            )
            bridges = [
                self._device_bridge(device, publish_event, reporter) for device in settings.devices
            ]
            for bridge in bridges:
                stack.callback(bridge.close)
                replies = self._subscribe(inbox, bridge)
                if settings.query_model:
                    bridge.model_query = ModelVersionQuery(
                        self._session, bridge.device, replies, stop=stop
                    )
                    bridge.model_query.start(
                        attempts=STARTUP_QUERY_ATTEMPTS, retry_interval_s=STARTUP_QUERY_RETRY_S
                    )
            stack.enter_context(Presence(self._session, SERVICE, settings.devices))
            logger.info("%s ready for devices %s", SERVICE, ", ".join(settings.devices))
            self._loop(inbox, bridges, reporter, stop)
            for bridge in bridges:
                if bridge.model_query is not None:
                    bridge.model_query.join()

    def _device_bridge(
        self, device: str, publish_event: Callable[[Event], None], reporter: RejectionReporter
    ) -> DeviceBridge:
        settings = self._settings
        safety = MotorSafety(
            SafetySettings(
                watchdog_timeout_s=settings.watchdog_timeout_ms / 1e3,
                calibration_lapse_s=settings.calibration_lapse_s,
            ),
            MotionLimits(
                settings.min_position_counts,
                settings.max_position_counts,
                settings.max_speed_counts_per_s,
            ),
            model_version=settings.model_version,
        )
        driver = self._driver_factory(device, self._clock_ns())
        return DeviceBridge(
            self._session, device, safety, driver, publish_event, reporter, self._clock_ns
        )

    @staticmethod
    def _subscribe(inbox: Inbox, bridge: DeviceBridge) -> Subscription[ModelAnnouncement]:
        """Subscribe to the device's inputs; return the mailbox for model query replies."""
        device, urgent = bridge.device, Precedence.URGENT
        # Override and model first when input queues up: both change what an intent means.
        inbox.subscribe(keys.override(device), Override, bridge.on_override, precedence=urgent)
        inbox.subscribe(keys.model(device), ModelAnnouncement, bridge.on_model, precedence=urgent)
        inbox.subscribe(
            keys.calibration_motor(device),
            CalibrationMotorCommand,
            bridge.on_calibration,
            precedence=urgent,
        )
        inbox.subscribe(keys.intent(device), IntentMessage, bridge.on_intent)
        inbox.subscribe(keys.features(device), FeatureVector, bridge.on_features)
        return inbox.mailbox(
            keys.model(device), ModelAnnouncement, bridge.on_model_reply, precedence=urgent
        )

    def _loop(
        self,
        inbox: Inbox,
        bridges: list[DeviceBridge],
        reporter: RejectionReporter,
        stop: threading.Event,
    ) -> None:
        period_ns = round(1e9 / self._settings.state_rate_hz)
        next_state_ns = self._clock_ns()
        while not stop.is_set():
            # Wake at least once per state period, so the watchdog is never late by more.
            inbox.dispatch(max(next_state_ns - self._clock_ns(), 0) / 1e9)
            now_ns = self._clock_ns()
            for bridge in bridges:
                bridge.step(now_ns)
            if now_ns >= next_state_ns:
                for bridge in bridges:
                    bridge.publish_state()
                next_state_ns += period_ns
                if next_state_ns <= now_ns:  # fell behind: skip missed states, do not burst
                    next_state_ns = now_ns + period_ns
            reporter.flush()
