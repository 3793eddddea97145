"""The motor bridge's safety logic for one device: pure, clock passed in, unit-tested alone.

What moves the motor, highest precedence first:

1. **Motion-limit fault** — a reading outside the position limits or faster than the speed
   limit holds the motor until readings are back within limits. A runaway or a broken encoder
   is not something any command can be trusted to fix, so not even the override drives then.
2. **Override pressed** — retract the tendon (the hand opens), whatever the classifier says,
   and whether or not intents arrive. The override has two origins (``override_origins``):
   the device's emergency button (``keys.override``) and the therapists' override from the
   control plane (``keys.therapist_override``). It is pressed while *any* origin is pressed:
   one person letting go must not close the hand another one holds open. An origin repeating
   its state changes nothing; each change is an event naming the origin.
3. **Override released** — when the last pressed origin releases: extend the tendon (the hand
   can close), as the paper's button does, until the next fresh intent; then control returns
   to the classifier, starting from "extend" (so a relax intent keeps the hand where the
   release put it).
4. **Calibration** — while a calibration runs, the protocol's motor command
   (``CalibrationMotorCommand`` on ``keys.calibration_motor``) instead of the classifier's.
   The runner repeats it faster than ``watchdog_timeout_s``: when it falls silent for longer,
   the motor is held (the watchdog); silent for ``calibration_lapse_s`` (at least the
   watchdog timeout), the calibration lapses. When it ends (``active=False``) or lapses,
   the motor is held until the next fresh intent, and the classifier resumes from the
   calibration's last command. Intents are checked and counted as ever meanwhile, but
   do not move the motor, and the intent watchdog below does not apply.
5. **Watchdog** — hold the motor in place when no fresh intent arrived for
   ``watchdog_timeout_s`` of wall time, or when the feature stream's sensor time ran more than
   that ahead of the last intent (intents stopped, by sensor time, at any replay speed). Also
   held from start until the first fresh intent. The next fresh intent releases the hold.
6. **Classifier** — the paper's rule ``next_motor_command(intent, previous)``.

An intent is *fresh* unless it is rejected, which it is (and it never moves the motor) when
its model version is not accepted, when it waited longer than the timeout between arrival and
processing (stale by wall time), when its sensor time is more than the timeout behind the
latest feature tick (stale by sensor time), or when its tick was sensed more than the timeout
ago by the host's clock (``sensor_clock``: a source that stalled and floods its backlog, whose
every tick is fresh by sensor time and none by the patient's; or a bridge starved of CPU).

Accepted model versions are the two most recently known (``held_intents``): the
``--model-version`` start value and the versions announced on ``keys.model(device)`` or
reported by its queryables. An intent of the next version may overtake that version's
announcement: it is *held*, for at most ``watchdog_timeout_s``, with every intent after it
behind it. While intents are held nothing about the motor changes (a held intent is not fresh,
so the watchdog keeps running); when the version is known, they are handled in arrival order
exactly as if they had just arrived, staleness checks included. The motor therefore never
moves on an unknown version.
"""

from __future__ import annotations

from orthosis.intents import INITIAL_MOTOR_COMMAND, MotorCommand, next_motor_command
from orthosis.model.model_lineage import AcceptedModelVersions
from orthosis.wire.messages import CalibrationMotorCommand, IntentMessage, Override
from orthosis_services.bus.notice import Notice
from orthosis_services.motor_bridge.behaviour import (
    Behaviour,
    CommandDecision,
    Outcome,
    OverrideState,
    Rejection,
    effective_behaviour,
)
from orthosis_services.motor_bridge.calibration_watch import (
    RunningCalibration,
    Silence,
    ended,
    silence,
    started,
)
from orthosis_services.motor_bridge.held_intents import HeldIntents
from orthosis_services.motor_bridge.motion_limits import MotionLimits, SafetySettings
from orthosis_services.motor_bridge.motor_driver import MotorReading
from orthosis_services.motor_bridge.override_origins import OverrideOrigin, OverrideOrigins
from orthosis_services.motor_bridge.sensor_clock import SensorClock


class MotorSafety:
    """Safety state of one device. Feed it inputs; apply and publish what it returns."""

    def __init__(
        self,
        settings: SafetySettings | None = None,
        limits: MotionLimits | None = None,
        *,
        model_version: int | None = None,
    ) -> None:
        self.settings = settings if settings is not None else SafetySettings()
        self.limits = limits if limits is not None else MotionLimits()
        self._versions = AcceptedModelVersions(model_version)
        self._held = HeldIntents(
            self._versions, self.settings.watchdog_timeout_ns, self.settings.watchdog_timeout_s
        )
        self._classifier_command = INITIAL_MOTOR_COMMAND
        self._fresh = False  # a fresh intent arrived and the watchdog has not expired since
        self._override: OverrideState = "none"  # of all origins together
        self._override_origins = OverrideOrigins()
        self._fault: str | None = None
        self._last_seq = 0
        self._last_sensor_time_ns: int | None = None
        self._last_received_ns: int | None = None
        self._last_model_version: int | None = None
        self._latest_feature_time_ns: int | None = None
        self._sensor_clock = SensorClock()
        self._calibration: RunningCalibration | None = None
        self._behaviour = self._effective()

    @property
    def behaviour(self) -> Behaviour:
        return self._behaviour

    @property
    def override_pressed(self) -> bool:
        return self._override == "pressed"

    @property
    def calibrating(self) -> bool:
        return self._calibration is not None

    @property
    def accepted_model_versions(self) -> frozenset[int]:
        return self._versions.accepted

    @property
    def held_intents(self) -> int:
        """How many intents wait for their model version."""
        return len(self._held)

    @property
    def watchdog_deadline_ns(self) -> int | None:
        """When the wall-time watchdog holds the motor unless a fresh intent comes first
        (None: it holds already, or no intent came yet)."""
        if not self._fresh or self._last_received_ns is None:
            return None
        return self._last_received_ns + self.settings.watchdog_timeout_ns

    @property
    def sensor_time_ns(self) -> int:
        """The newest sensor time this device's inputs have shown (0 before any)."""
        times = [t for t in (self._latest_feature_time_ns, self._last_sensor_time_ns) if t]
        return max(times, default=0)

    def intent(self, message: IntentMessage, *, received_ns: int, now_ns: int) -> Outcome:
        """One intent: a decision, a rejection, or held for its model version."""
        if not self._held.may_wait(message.model_version):
            return Outcome(rejection=self._held.unknown_version(message))
        rejection = self._stale(message, received_ns, now_ns)
        if rejection is not None:
            return Outcome(rejection=rejection)
        if not self._held and message.model_version in self.accepted_model_versions:
            return self._accept(message, received_ns)
        held = self._held.hold(message, received_ns)
        if isinstance(held, Rejection):
            return Outcome(rejection=held)
        return Outcome(events=() if held is None else (held,), held=True)

    def _accept(self, message: IntentMessage, received_ns: int) -> Outcome:
        was_holding = self._behaviour.hold
        self._last_seq, self._last_sensor_time_ns = message.seq, message.sensor_time_ns
        self._last_received_ns, self._last_model_version = received_ns, message.model_version
        self._classifier_command = next_motor_command(message.intent, self._classifier_command)
        self._fresh = True
        events: list[Notice] = []
        if self._override == "released":
            self._override = "none"
            events.append(Notice("override_cleared", "info", "classifier control resumed"))
        behaviour = self._effective()
        if was_holding and not behaviour.hold:
            events.append(Notice("watchdog_release", "info", "fresh intent: motor released"))
        self._behaviour = behaviour
        return Outcome(self._decision(), tuple(events))

    def features(self, sensor_time_ns: int, *, received_ns: int | None = None) -> Outcome:
        """A feature tick: the device's sensor clock, for the sensor-time watchdog; with its
        arrival (monotonic), for the age of intents by the host's clock too."""
        self._latest_feature_time_ns = sensor_time_ns
        if received_ns is not None:
            self._sensor_clock.observe(sensor_time_ns, received_ns)
        last = self._last_sensor_time_ns
        timeout = self.settings.watchdog_timeout_ns
        if self._fresh and last is not None and sensor_time_ns - last > timeout:
            lag_ms = (sensor_time_ns - last) / 1e6
            return self._expire(f"no intent for {lag_ms:.0f} ms of sensor time", "sensor_time")
        return Outcome()

    def calibration(self, message: CalibrationMotorCommand, *, received_ns: int) -> Outcome:
        """The protocol's motor command of a running calibration, or its end."""
        current = self._calibration
        running = current is not None and current.calibration_id == message.calibration_id
        if not message.active:
            # The end of a calibration that is not running changes nothing.
            return self._end_calibration(ended(message.calibration_id)) if running else Outcome()
        events: list[Notice] = []
        if current is None or not running:
            events.append(started(message.calibration_id))
        elif not current.fresh:
            events.append(Notice("watchdog_release", "info", "calibration command resumed"))
        self._calibration = RunningCalibration(message.calibration_id, message.command, received_ns)
        if self._override == "released":  # as the next fresh intent does outside calibration
            self._override = "none"
            events.append(Notice("override_cleared", "info", "calibration control resumed"))
        return self._apply(tuple(events))

    def _end_calibration(self, event: Notice) -> Outcome:
        assert self._calibration is not None
        self._classifier_command = self._calibration.command
        self._calibration = None
        self._fresh = False  # held until the next fresh intent, as at start
        return self._apply((event,))

    def _calibration_watchdog(self, now_ns: int) -> Outcome:
        calibration = self._calibration
        found = None if calibration is None else silence(calibration, now_ns, self.settings)
        if calibration is None or found is None:
            return Outcome()
        what, notice = found
        if what is Silence.LAPSE:
            return self._end_calibration(notice)
        calibration.fresh = False
        return self._apply((notice,))

    def tick(self, now_ns: int) -> tuple[Outcome, ...]:
        """Call every loop with the monotonic clock: held intents whose deadline passed, then
        the wall-time watchdog (of the calibration, while one runs)."""
        outcomes = self._release_held(now_ns)
        calibration = self._calibration_watchdog(now_ns)
        if calibration != Outcome():
            outcomes.append(calibration)
        last = self._last_received_ns
        timeout = self.settings.watchdog_timeout_ns
        if self._fresh and last is not None and now_ns - last > timeout:
            expired = self._expire(f"no intent for {(now_ns - last) / 1e6:.0f} ms", "wall_time")
            if expired != Outcome():  # not masked by the override
                outcomes.append(expired)
        return tuple(outcomes)

    @property
    def override_pressed_by(self) -> tuple[OverrideOrigin, ...]:
        """The origins pressing the override now (empty when it is not pressed)."""
        return self._override_origins.pressing

    def override(self, message: Override, origin: OverrideOrigin) -> Outcome:
        """One origin's override message: pressed or released by that origin."""
        change = self._override_origins.press(origin, pressed=message.pressed)
        if change is None:
            return Outcome()  # a repeat of this origin's state changes nothing
        if change.pressed and not change.was_pressed:
            self._override = "pressed"
        elif change.was_pressed and not change.pressed:
            self._override = "released"
            self._classifier_command = MotorCommand.EXTEND_TENDON
        # Otherwise another origin still presses: the motor's behaviour stays, the event says who.
        return self._apply((change.notice,))

    def model(self, model_version: int, *, now_ns: int) -> tuple[Outcome, ...]:
        """An announced version becomes the current one; then the intents held for it."""
        if not self._versions.announced(model_version):
            return ()
        return self._accepted(model_version, now_ns)

    def model_reported(self, model_version: int, *, now_ns: int) -> tuple[Outcome, ...]:
        """A version a queryable reports as current: taken like an announcement if it is newer
        than the current version, else ignored (announced meanwhile, or a lagging service)."""
        if not self._versions.reported(model_version):
            return ()
        return self._accepted(model_version, now_ns)

    def _accepted(self, model_version: int, now_ns: int) -> tuple[Outcome, ...]:
        released = self._release_held(now_ns)
        accepted = sorted(self.accepted_model_versions)
        event = Notice(
            "model_accepted",
            "info",
            f"model version {model_version} accepted (accepting {accepted})",
            {
                "model_version": model_version,
                "accepted_model_versions": accepted,
                "released_intents": len(released),
            },
        )
        return (Outcome(events=(event,)), *released)

    def reading(self, reading: MotorReading) -> Outcome:
        """A motor reading, checked against the motion limits."""
        violation = self.limits.violation(reading)
        if violation is not None and self._fault is None:
            self._fault = violation
            return self._apply((Notice("motion_limit", "error", f"holding: {violation}"),))
        if violation is None and self._fault is not None:
            self._fault = None
            return self._apply((Notice("motion_limit_cleared", "info", "back within limits"),))
        return Outcome()

    def _release_held(self, now_ns: int) -> list[Outcome]:
        """Handle the held intents that need wait no longer, in arrival order."""
        outcomes = []
        for held, unknown in self._held.due(now_ns):
            rejection = unknown or self._stale(held.message, held.received_ns, now_ns)
            outcomes.append(
                Outcome(rejection=rejection)
                if rejection is not None
                else self._accept(held.message, held.received_ns)
            )
        return outcomes

    def _stale(self, message: IntentMessage, received_ns: int, now_ns: int) -> Rejection | None:
        timeout = self.settings.watchdog_timeout_ns
        if now_ns - received_ns > timeout:
            return Rejection(
                "stale_intent",
                f"seq {message.seq} waited {(now_ns - received_ns) / 1e6:.0f} ms before processing",
                message.sensor_time_ns,
            )
        if self.settings.intent_needs_a_feature and not self._sensor_clock.observed:
            return Rejection(
                "stale_intent",
                f"seq {message.seq} came before the device's first feature tick: how long ago "
                "it was sensed cannot be told by the host's clock yet",
                message.sensor_time_ns,
            )
        age = self._sensor_clock.age_ns(message.sensor_time_ns, now_ns)
        if age > timeout:
            return Rejection(
                "stale_intent",
                f"seq {message.seq} was sensed {age / 1e6:.0f} ms ago by the host's clock (a "
                "stalled source working off its backlog, or a bridge starved of CPU)",
                message.sensor_time_ns,
            )
        latest = self._latest_feature_time_ns
        if latest is not None and latest - message.sensor_time_ns > timeout:
            return Rejection(
                "stale_intent",
                f"seq {message.seq} is {(latest - message.sensor_time_ns) / 1e6:.0f} ms of "
                "sensor time behind the feature stream",
                message.sensor_time_ns,
            )
        return None

    def _expire(self, text: str, clock: str) -> Outcome:
        self._fresh = False
        if self._effective() == self._behaviour:
            return Outcome()  # masked by the override: nothing changes for the motor
        return self._apply(
            (Notice("watchdog_hold", "warning", f"holding: {text}", {"clock": clock}),)
        )

    def _apply(self, events: tuple[Notice, ...]) -> Outcome:
        behaviour = self._effective()
        changed = behaviour != self._behaviour
        self._behaviour = behaviour
        return Outcome(self._decision() if changed else None, events)

    def _effective(self) -> Behaviour:
        return effective_behaviour(
            fault=self._fault is not None,
            override=self._override,
            calibration=self._calibration,
            fresh=self._fresh,
            classifier_command=self._classifier_command,
        )

    def _decision(self) -> CommandDecision:
        return CommandDecision(
            self._behaviour,
            self._last_seq,
            self._last_sensor_time_ns or 0,
            self._last_model_version,
        )
