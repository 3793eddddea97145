"""The motor bridge's safety logic for one device: pure, clock passed in, unit-tested alone.

What moves the motor, highest precedence first:

1. **Motion-limit fault** — a reading outside the position limits or faster than the speed
   limit holds the motor until readings are back within limits. A runaway or a broken encoder
   is not something any command can be trusted to fix, so not even the override drives then.
2. **Override pressed** — retract the tendon (the hand opens), whatever the classifier says,
   and whether or not intents arrive.
3. **Override released** — extend the tendon (the hand can close), as the paper's button does,
   until the next fresh intent; then control returns to the classifier, starting from
   "extend" (so a relax intent keeps the hand where the release put it).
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
processing (stale by wall time), or when its sensor time is more than the timeout behind the
latest feature tick (stale by sensor time).

Accepted model versions are the two most recently known: the ``--model-version`` start value
and the versions announced on ``keys.model(device)``. The previous one stays accepted because
the inference service adopts an update between ticks, so intents of the old model may still
arrive just after the announcement; an intent of any older or never-announced version comes
from a service out of step with the system and is rejected. A version that a queryable
reports (``model_reported``: the start-up query, or one made while intents are held) is taken
only if it is newer than the current one, because a reply may be older than an announcement
handled meanwhile; announcements themselves are taken in the order they arrive.

**Held intents.** An intent of the *next* version (exactly one above the current one) can
overtake that version's announcement: the two travel different paths at different priorities.
Rejecting it would make a lockstep gateway, which waits for the command of every tick, stall.
So such an intent is *held*, for at most ``watchdog_timeout_s`` from its arrival, and every
intent arriving after it is held behind it, so that intents are still handled in order. While
intents are held nothing about the motor changes: a held intent is not fresh, so the
watchdog keeps running on wall time and may hold the motor meanwhile. When the version is
announced (or reported), the held intents are handled in arrival order exactly as if they had
just arrived — accepted-version and staleness checks included — each giving its command. When
the deadline of the first held intent passes with its version still unknown, it is rejected
(``unknown_model_version``: counted and reported like any rejection) and the ones behind it
are looked at in turn. An intent of any other unknown version is rejected at once, and at most
``MAX_HELD_INTENTS`` are held. The motor therefore never moves on an unknown version, and an
announcement that comes at most the timeout after the intent costs no command.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from orthosis.intents import INITIAL_MOTOR_COMMAND, MotorCommand, next_motor_command
from orthosis.wire.messages import CalibrationMotorCommand, IntentMessage, Override, Severity
from orthosis_services.motor_bridge.motor_driver import MotorReading

Source = Literal["classifier", "override", "watchdog", "calibration"]
_OverrideState = Literal["none", "pressed", "released"]

MAX_HELD_INTENTS = 1024
"""At most this many intents wait for their model version (10 s of intents at 100 Hz)."""


@dataclass(frozen=True)
class SafetySettings:
    watchdog_timeout_s: float = 0.1
    calibration_lapse_s: float = 2.0

    def __post_init__(self) -> None:
        if not self.watchdog_timeout_s > 0:
            raise ValueError(f"watchdog_timeout_s must be positive, got {self.watchdog_timeout_s}")
        if not self.calibration_lapse_s > 0:
            raise ValueError(
                f"calibration_lapse_s must be positive, got {self.calibration_lapse_s}"
            )

    @property
    def watchdog_timeout_ns(self) -> int:
        return round(self.watchdog_timeout_s * 1e9)

    @property
    def calibration_lapse_ns(self) -> int:
        """Never shorter than the watchdog timeout: a silent calibration is held first."""
        return round(max(self.calibration_lapse_s, self.watchdog_timeout_s) * 1e9)


@dataclass(frozen=True)
class MotionLimits:
    """Limits the bridge checks every reading against (wider than the motor's own range, so a
    healthy motor never trips them)."""

    min_position_counts: float = -200.0
    max_position_counts: float = 5_600.0
    max_speed_counts_per_s: float = 6_000.0

    def violation(self, reading: MotorReading) -> str | None:
        position, speed = reading.position_counts, abs(reading.velocity_counts_per_s)
        if not self.min_position_counts <= position <= self.max_position_counts:
            return (
                f"position {position:.0f} counts is outside "
                f"[{self.min_position_counts:.0f}, {self.max_position_counts:.0f}]"
            )
        if speed > self.max_speed_counts_per_s:
            return f"speed {speed:.0f} counts/s exceeds {self.max_speed_counts_per_s:.0f}"
        return None


@dataclass(frozen=True)
class Behaviour:
    """What the motor does: drive toward ``command``'s end position, or hold in place.

    When holding, ``command`` is the classifier's last command (the one it resumes from)."""

    command: MotorCommand
    source: Source
    hold: bool


@dataclass(frozen=True)
class CommandDecision:
    """A motor command to apply and publish. ``seq``, ``sensor_time_ns`` and ``model_version``
    are those of the intent that caused it, or of the last accepted intent (0 / None before
    any) when the watchdog, the override or a fault acted."""

    behaviour: Behaviour
    seq: int
    sensor_time_ns: int
    model_version: int | None


@dataclass(frozen=True)
class SafetyEvent:
    kind: str
    severity: Severity
    text: str
    details: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Rejection:
    """An intent refused; ``sensor_time_ns`` is the intent's."""

    reason: str
    text: str
    sensor_time_ns: int | None = None


@dataclass(frozen=True)
class Outcome:
    """What one input leads to. An intent gives a ``decision``, a ``rejection``, or neither
    with ``held`` set (it waits for its model version, see the module docstring)."""

    decision: CommandDecision | None = None
    events: tuple[SafetyEvent, ...] = ()
    rejection: Rejection | None = None
    held: bool = False


@dataclass
class _Calibration:
    """A running calibration: its id, the protocol's command, when it last spoke."""

    calibration_id: str
    command: MotorCommand
    received_ns: int
    fresh: bool = True


@dataclass(frozen=True)
class _HeldIntent:
    message: IntentMessage
    received_ns: int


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
        self._current_model = model_version
        self._previous_model: int | None = None
        self._classifier_command = INITIAL_MOTOR_COMMAND
        self._fresh = False  # a fresh intent arrived and the watchdog has not expired since
        self._override: _OverrideState = "none"
        self._fault: str | None = None
        self._last_seq = 0
        self._last_sensor_time_ns: int | None = None
        self._last_received_ns: int | None = None
        self._last_model_version: int | None = None
        self._latest_feature_time_ns: int | None = None
        self._held: deque[_HeldIntent] = deque()
        self._calibration: _Calibration | None = None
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
        return frozenset(v for v in (self._current_model, self._previous_model) if v is not None)

    @property
    def held_intents(self) -> int:
        """How many intents wait for their model version."""
        return len(self._held)

    @property
    def sensor_time_ns(self) -> int:
        """The newest sensor time this device's inputs have shown (0 before any)."""
        times = [t for t in (self._latest_feature_time_ns, self._last_sensor_time_ns) if t]
        return max(times, default=0)

    def intent(self, message: IntentMessage, *, received_ns: int, now_ns: int) -> Outcome:
        """One intent: a decision, a rejection, or held for its model version."""
        version = message.model_version
        if version not in self.accepted_model_versions and not self._is_next(version):
            return Outcome(rejection=self._unknown_version(message, ""))
        rejection = self._stale(message, received_ns, now_ns)
        if rejection is not None:
            return Outcome(rejection=rejection)
        if not self._held and version in self.accepted_model_versions:
            return self._accept(message, received_ns)
        if len(self._held) >= MAX_HELD_INTENTS:
            return Outcome(
                rejection=Rejection(
                    "too_many_held_intents",
                    f"seq {message.seq}: {len(self._held)} intents already wait for model "
                    f"version {self._held[0].message.model_version}",
                    message.sensor_time_ns,
                )
            )
        self._held.append(_HeldIntent(message, received_ns))
        if len(self._held) > 1:
            return Outcome(held=True)
        timeout_ms = self.settings.watchdog_timeout_s * 1e3
        event = SafetyEvent(
            "intents_held",
            "info",
            f"holding seq {message.seq} for at most {timeout_ms:g} ms: its model version "
            f"{version} is not announced yet",
            {"seq": message.seq, "model_version": version},
        )
        return Outcome(events=(event,), held=True)

    def _accept(self, message: IntentMessage, received_ns: int) -> Outcome:
        was_holding = self._behaviour.hold
        self._last_seq, self._last_sensor_time_ns = message.seq, message.sensor_time_ns
        self._last_received_ns, self._last_model_version = received_ns, message.model_version
        self._classifier_command = next_motor_command(message.intent, self._classifier_command)
        self._fresh = True
        events: list[SafetyEvent] = []
        if self._override == "released":
            self._override = "none"
            events.append(SafetyEvent("override_cleared", "info", "classifier control resumed"))
        behaviour = self._effective()
        if was_holding and not behaviour.hold:
            events.append(SafetyEvent("watchdog_release", "info", "fresh intent: motor released"))
        self._behaviour = behaviour
        return Outcome(self._decision(), tuple(events))

    def features(self, sensor_time_ns: int) -> Outcome:
        """A feature tick: the device's sensor clock, for the sensor-time watchdog."""
        self._latest_feature_time_ns = sensor_time_ns
        last = self._last_sensor_time_ns
        timeout = self.settings.watchdog_timeout_ns
        if self._fresh and last is not None and sensor_time_ns - last > timeout:
            lag_ms = (sensor_time_ns - last) / 1e6
            return self._expire(f"no intent for {lag_ms:.0f} ms of sensor time", "sensor_time")
        return Outcome()

    def calibration(self, message: CalibrationMotorCommand, *, received_ns: int) -> Outcome:
        """The protocol's motor command of a running calibration, or its end."""
        current = self._calibration
        if not message.active:
            if current is None or current.calibration_id != message.calibration_id:
                return Outcome()  # the end of a calibration that is not running changes nothing
            return self._end_calibration(
                SafetyEvent(
                    "calibration_ended",
                    "info",
                    f"calibration {message.calibration_id} ended: holding until the next "
                    "fresh intent",
                )
            )
        events: list[SafetyEvent] = []
        if current is None or current.calibration_id != message.calibration_id:
            events.append(
                SafetyEvent(
                    "calibration_started",
                    "info",
                    f"calibration {message.calibration_id}: the protocol drives the motor",
                    {"calibration_id": message.calibration_id},
                )
            )
        elif not current.fresh:
            events.append(SafetyEvent("watchdog_release", "info", "calibration command resumed"))
        self._calibration = _Calibration(message.calibration_id, message.command, received_ns)
        if self._override == "released":  # as the next fresh intent does outside calibration
            self._override = "none"
            events.append(SafetyEvent("override_cleared", "info", "calibration control resumed"))
        return self._apply(tuple(events))

    def _end_calibration(self, event: SafetyEvent) -> Outcome:
        assert self._calibration is not None
        self._classifier_command = self._calibration.command
        self._calibration = None
        self._fresh = False  # held until the next fresh intent, as at start
        return self._apply((event,))

    def _calibration_watchdog(self, now_ns: int) -> Outcome:
        calibration = self._calibration
        if calibration is None:
            return Outcome()
        silent_ns = now_ns - calibration.received_ns
        if silent_ns > self.settings.calibration_lapse_ns:
            return self._end_calibration(
                SafetyEvent(
                    "calibration_lapsed",
                    "warning",
                    f"no calibration command for {silent_ns / 1e6:.0f} ms: calibration "
                    f"{calibration.calibration_id} lapsed, holding",
                )
            )
        if calibration.fresh and silent_ns > self.settings.watchdog_timeout_ns:
            calibration.fresh = False
            text = f"holding: no calibration command for {silent_ns / 1e6:.0f} ms"
            return self._apply(
                (SafetyEvent("watchdog_hold", "warning", text, {"clock": "calibration"}),)
            )
        return Outcome()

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

    def override(self, message: Override) -> Outcome:
        if message.pressed and self._override != "pressed":
            self._override = "pressed"
            event = SafetyEvent("override_pressed", "warning", "override: retracting tendon")
        elif not message.pressed and self._override == "pressed":
            self._override = "released"
            self._classifier_command = MotorCommand.EXTEND_TENDON
            event = SafetyEvent(
                "override_released",
                "info",
                "override released: extending tendon until the next fresh intent",
            )
        else:
            return Outcome()  # a repeat of the current state changes nothing
        return self._apply((event,))

    def model(self, model_version: int, *, now_ns: int) -> tuple[Outcome, ...]:
        """An announced version becomes the current one; then the intents held for it."""
        if model_version == self._current_model:
            return ()
        self._previous_model, self._current_model = self._current_model, model_version
        released = self._release_held(now_ns)
        accepted = sorted(self.accepted_model_versions)
        event = SafetyEvent(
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

    def model_reported(self, model_version: int, *, now_ns: int) -> tuple[Outcome, ...]:
        """A version a queryable reports as current: taken like an announcement if it is newer
        than the current version, else ignored (announced meanwhile, or a lagging service)."""
        current = self._current_model
        if current is not None and model_version <= current:
            return ()
        return self.model(model_version, now_ns=now_ns)

    def reading(self, reading: MotorReading) -> Outcome:
        """A motor reading, checked against the motion limits."""
        violation = self.limits.violation(reading)
        if violation is not None and self._fault is None:
            self._fault = violation
            return self._apply((SafetyEvent("motion_limit", "error", f"holding: {violation}"),))
        if violation is None and self._fault is not None:
            self._fault = None
            return self._apply((SafetyEvent("motion_limit_cleared", "info", "back within limits"),))
        return Outcome()

    def _is_next(self, model_version: int) -> bool:
        return self._current_model is not None and model_version == self._current_model + 1

    def _release_held(self, now_ns: int) -> list[Outcome]:
        """Handle held intents from the first on, while each is of an accepted version or
        past its deadline; stop at the first that may still wait."""
        outcomes = []
        timeout = self.settings.watchdog_timeout_ns
        while self._held:
            first = self._held[0]
            message, version = first.message, first.message.model_version
            accepted = version in self.accepted_model_versions
            if not accepted and self._is_next(version) and now_ns - first.received_ns <= timeout:
                break
            self._held.popleft()
            if not accepted:
                waited = f" within {(now_ns - first.received_ns) / 1e6:.0f} ms"
                outcomes.append(Outcome(rejection=self._unknown_version(message, waited)))
                continue
            rejection = self._stale(message, first.received_ns, now_ns)
            outcomes.append(
                Outcome(rejection=rejection)
                if rejection is not None
                else self._accept(message, first.received_ns)
            )
        return outcomes

    def _unknown_version(self, message: IntentMessage, waited: str) -> Rejection:
        announced = f" (not announced{waited})" if waited else ""
        return Rejection(
            "unknown_model_version",
            f"model_version {message.model_version} of seq {message.seq} is not accepted"
            f"{announced}; accepting {sorted(self.accepted_model_versions) or 'none yet'}",
            message.sensor_time_ns,
        )

    def _stale(self, message: IntentMessage, received_ns: int, now_ns: int) -> Rejection | None:
        timeout = self.settings.watchdog_timeout_ns
        if now_ns - received_ns > timeout:
            return Rejection(
                "stale_intent",
                f"seq {message.seq} waited {(now_ns - received_ns) / 1e6:.0f} ms before processing",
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
            (SafetyEvent("watchdog_hold", "warning", f"holding: {text}", {"clock": clock}),)
        )

    def _apply(self, events: tuple[SafetyEvent, ...]) -> Outcome:
        behaviour = self._effective()
        changed = behaviour != self._behaviour
        self._behaviour = behaviour
        return Outcome(self._decision() if changed else None, events)

    def _effective(self) -> Behaviour:
        if self._fault is not None:
            return Behaviour(self._classifier_command, "watchdog", hold=True)
        if self._override == "pressed":
            return Behaviour(MotorCommand.RETRACT_TENDON, "override", hold=False)
        if self._override == "released":
            return Behaviour(MotorCommand.EXTEND_TENDON, "override", hold=False)
        calibration = self._calibration
        if calibration is not None:
            if not calibration.fresh:
                return Behaviour(calibration.command, "watchdog", hold=True)
            return Behaviour(calibration.command, "calibration", hold=False)
        if not self._fresh:
            return Behaviour(self._classifier_command, "watchdog", hold=True)
        return Behaviour(self._classifier_command, "classifier", hold=False)

    def _decision(self) -> CommandDecision:
        return CommandDecision(
            self._behaviour,
            self._last_seq,
            self._last_sensor_time_ns or 0,
            self._last_model_version,
        )
