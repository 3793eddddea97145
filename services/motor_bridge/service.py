"""The motor bridge: intents in, motor commands out, safety first, one state per device.

Per device it subscribes to ``intent``, ``override`` (the device's button) and
``override/therapist`` (the control plane's), ``model``, ``features`` (the sensor
clock of the sensor-time watchdog) and ``calibration/motor`` (a running calibration),
drives a ``MotorDriver`` as ``MotorSafety`` decides, and
publishes a ``MotorCommandMessage`` per processed intent and per safety action, a
``MotorState`` at ``state_rate_hz`` and ``Event``s. All of it runs in the thread calling
``serve``; devices share nothing but the session. With ``query_model`` it asks the model
queryables for the versions they run at start-up, and again when an intent of a version not
announced yet arrives; the two newest versions they report — the two a bridge accepts — are
handed to the worker oldest first.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace

import zenoh

from orthosis.wire import keys
from orthosis.wire.keys import Modality
from orthosis.wire.messages import (
    CalibrationMotorCommand,
    FeatureVector,
    IntentMessage,
    ModelAnnouncement,
    MotorCommandMessage,
    MotorPositionSample,
    MotorState,
    Override,
)
from orthosis_services.bus import (
    InputRejectedError,
    Precedence,
    Received,
)
from orthosis_services.bus.device_runner import DeviceContext, serve_devices
from orthosis_services.bus.model_follower import Origin
from orthosis_services.bus.notice import Notice
from orthosis_services.motor_bridge.behaviour import Outcome
from orthosis_services.motor_bridge.motion_limits import MotionLimits, SafetySettings
from orthosis_services.motor_bridge.motor_driver import MotorDriver, SimulatedMotor
from orthosis_services.motor_bridge.safety import MotorSafety
from orthosis_services.motor_bridge.serial_motor import SerialMotorDriver, serial_port_opener
from orthosis_services.motor_bridge.settings import MotorBridgeSettings

SERVICE = "motor_bridge"

# At start-up the other services may come up after the bridge: keep asking for ~5 s.
STARTUP_QUERY_ATTEMPTS, STARTUP_QUERY_RETRY_S = 10, 0.5
# While intents are held the version exists already (inference serves what it runs).
HELD_QUERY_ATTEMPTS, HELD_QUERY_RETRY_S = 3, 0.05
NEWEST_VERSIONS = 2  # the current and the previous version are accepted

DriverFactory = Callable[[str, int], MotorDriver]
"""Makes the driver of a device, given the device id and the bridge's clock at start (ns)."""


def simulated_driver(_device: str, start_ns: int) -> MotorDriver:
    return SimulatedMotor(start_ns=start_ns)


def serial_drivers(settings: MotorBridgeSettings) -> DriverFactory:
    """The orthosis on the serial port of each device (``--motor serial --port ...``)."""
    port_of = dict(zip(settings.devices, settings.ports, strict=True))

    def make(device: str, start_ns: int) -> MotorDriver:
        path = port_of[device]
        return SerialMotorDriver(
            serial_port_opener(path, settings.baud),
            start_ns=start_ns,
            description=f"{device} serial port {path}",
        )

    return make


class DeviceBridge:
    """Everything of one device: its safety state, its driver and its publishers."""

    def __init__(
        self,
        context: DeviceContext,
        device: str,
        safety: MotorSafety,
        driver: MotorDriver,
        clock_ns: Callable[[], int],
        *,
        query_model: bool,
    ) -> None:
        inbox = context.inbox
        self.device = device
        self.safety = safety
        self.driver = driver
        self._reporter = context.reporter
        self._events = context.events(device)
        self._clock_ns = clock_ns
        self._commands = context.stream_publisher(keys.motor_command(device), MotorCommandMessage)
        self._states = context.stream_publisher(keys.motor_state(device), MotorState)
        self._state_seq = 0
        driver.hold()  # held until the first fresh intent
        urgent = Precedence.URGENT
        # Override and model first when input queues up: both change what an intent means.
        inbox.subscribe(keys.override(device), Override, self.on_button, precedence=urgent)
        inbox.subscribe(
            keys.therapist_override(device), Override, self.on_therapist, precedence=urgent
        )
        follower = context.follow_model(device, self.on_model)
        inbox.subscribe(
            keys.calibration_motor(device),
            CalibrationMotorCommand,
            self.on_calibration,
            precedence=urgent,
        )
        inbox.subscribe(keys.intent(device), IntentMessage, self.on_intent)
        inbox.subscribe(keys.features(device), FeatureVector, self.on_features)
        if isinstance(driver, SerialMotorDriver):
            # The line's one reader is the gateway: the encoder comes back over the bus.
            inbox.subscribe(
                keys.sensor(device, Modality.MOTOR), MotorPositionSample, self.on_encoder
            )
        self._connected = driver.connected
        if not self._connected:
            self._events.publish(self._link_notice())
        self._follower = follower if query_model else None
        if self._follower is not None:
            self._follower.query(
                attempts=STARTUP_QUERY_ATTEMPTS,
                retry_interval_s=STARTUP_QUERY_RETRY_S,
                newest=NEWEST_VERSIONS,
            )

    def close(self) -> None:
        self._commands.close()
        self._states.close()
        self.driver.close()

    def on_intent(self, received: Received[IntentMessage]) -> None:
        outcome = self.safety.intent(
            received.message, received_ns=received.received_ns, now_ns=self._clock_ns()
        )
        if outcome.rejection is not None:
            # Raised, not reported here: the inbox then does not consume the intent's seq.
            raise InputRejectedError(outcome.rejection.reason, outcome.rejection.text)
        self._apply(outcome)
        if outcome.held and self.safety.held_intents == 1 and self._follower is not None:
            # The announcement may have been lost (a full inbox drops it): ask for the version.
            self._follower.query(
                attempts=HELD_QUERY_ATTEMPTS,
                retry_interval_s=HELD_QUERY_RETRY_S,
                newest=NEWEST_VERSIONS,
            )

    def on_button(self, received: Received[Override]) -> None:
        """The device's emergency button."""
        self._apply(self.safety.override(received.message, "button"))

    def on_therapist(self, received: Received[Override]) -> None:
        """The therapists' override, from the control plane."""
        self._apply(self.safety.override(received.message, "therapist"))

    def on_model(self, received: Received[ModelAnnouncement], origin: Origin) -> None:
        """An announcement on ``keys.model``, or a queryable's reply: what it runs, possibly
        older than an announcement since."""
        version, now_ns = received.message.model_version, self._clock_ns()
        if origin is Origin.ANNOUNCED:
            self._apply_all(self.safety.model(version, now_ns=now_ns))
        else:
            self._apply_all(self.safety.model_reported(version, now_ns=now_ns))

    def on_calibration(self, received: Received[CalibrationMotorCommand]) -> None:
        """The protocol's motor command while a calibration runs (see ``safety``)."""
        self._apply(self.safety.calibration(received.message, received_ns=received.received_ns))

    def on_features(self, received: Received[FeatureVector]) -> None:
        message = received.message
        self._apply(self.safety.features(message.sensor_time_ns, received_ns=received.received_ns))

    def on_encoder(self, received: Received[MotorPositionSample]) -> None:
        assert isinstance(self.driver, SerialMotorDriver)
        sample = received.message
        self.driver.observe(sample.sensor_time_ns, sample.motor_position_counts)

    def _link_notice(self) -> Notice:
        if self._connected:
            return Notice("motor_port_restored", "info", "the motor's port is back")
        return Notice(
            "motor_port_lost",
            "error",
            "the motor's port is not there (unplugged?): its state is unknown, the device's "
            "firmware holds it on its own timeout; reconnecting",
        )

    def step(self, now_ns: int) -> None:
        """Advance the motor, check its reading and the wall-time watchdog."""
        self.driver.update(now_ns)
        if self.driver.connected != self._connected:
            self._connected = self.driver.connected
            notice = self._link_notice()
            self._events.publish(replace(notice, sensor_time_ns=self.safety.sensor_time_ns or None))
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
                connected=self._connected,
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
            commanded_ns = time.time_ns()
            self._commands.put(
                MotorCommandMessage(
                    device=self.device,
                    seq=decision.seq,
                    sensor_time_ns=decision.sensor_time_ns,
                    command=behaviour.command,
                    source=behaviour.source,
                    model_version=decision.model_version,
                    wall_time_ns=commanded_ns,
                )
            )
        sensor_time_ns = self.safety.sensor_time_ns or None
        for notice in outcome.events:
            self._events.publish(replace(notice, sensor_time_ns=sensor_time_ns))


class MotorBridge:
    """The service. Receives an open session; ``serve`` runs until ``stop`` is set.

    ``driver_factory`` is the injection point for other motor drivers (default: as the
    settings say, simulated or serial).
    """

    def __init__(
        self,
        session: zenoh.Session,
        settings: MotorBridgeSettings,
        *,
        driver_factory: DriverFactory | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self._session = session
        self._settings = settings
        if driver_factory is None:
            driver_factory = (
                serial_drivers(settings) if settings.motor == "serial" else simulated_driver
            )
        self._driver_factory = driver_factory
        self._clock_ns = clock_ns
        self._next_state_ns = 0  # when the next motor states are due (the service's clock)

    def serve(self, stop: threading.Event) -> None:
        period_ns = round(1e9 / self._settings.state_rate_hz)
        self._next_state_ns = self._clock_ns()

        def wake_s(bridges: Sequence[DeviceBridge]) -> float:
            # At the next state, or at a watchdog's deadline if that comes first: a lost
            # link holds the motor at its timeout, not up to a state period later.
            deadlines = [
                deadline
                for bridge in bridges
                if (deadline := bridge.safety.watchdog_deadline_ns) is not None
            ]
            wake_ns = min([self._next_state_ns, *(d + 1 for d in deadlines)])
            return max(wake_ns - self._clock_ns(), 0) / 1e9

        def step(bridges: Sequence[DeviceBridge]) -> None:
            self._step(bridges, period_ns)

        serve_devices(
            self._session,
            stop,
            SERVICE,
            self._settings,
            self._open_device,
            wake_s=wake_s,
            step=step,
        )

    def _open_device(self, context: DeviceContext, device: str) -> DeviceBridge:
        settings = self._settings
        safety = MotorSafety(
            SafetySettings(
                watchdog_timeout_s=settings.watchdog_timeout_ms / 1e3,
                calibration_lapse_s=settings.calibration_lapse_s,
                intent_needs_a_feature=settings.motor == "serial",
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
            context, device, safety, driver, self._clock_ns, query_model=settings.query_model
        )

    def _step(self, bridges: Sequence[DeviceBridge], period_ns: int) -> None:
        now_ns = self._clock_ns()
        for bridge in bridges:
            bridge.step(now_ns)
        if now_ns >= self._next_state_ns:
            for bridge in bridges:
                bridge.publish_state()
            self._next_state_ns += period_ns
            if self._next_state_ns <= now_ns:  # fell behind: skip missed states, do not burst
                self._next_state_ns = now_ns + period_ns
