"""What the motor does and what one input to the safety logic leads to, and the precedence
that decides it (see ``safety`` for why the order is what it is)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from orthosis.intents import MotorCommand
from orthosis_services.bus.notice import Notice
from orthosis_services.motor_bridge.calibration_watch import RunningCalibration

Source = Literal["classifier", "override", "watchdog", "calibration"]
OverrideState = Literal["none", "pressed", "released"]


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
class Rejection:
    """An intent refused; ``sensor_time_ns`` is the intent's."""

    reason: str
    text: str
    sensor_time_ns: int | None = None


@dataclass(frozen=True)
class Outcome:
    """What one input leads to. An intent gives a ``decision``, a ``rejection``, or neither
    with ``held`` set (it waits for its model version, see ``held_intents``)."""

    decision: CommandDecision | None = None
    events: tuple[Notice, ...] = ()
    rejection: Rejection | None = None
    held: bool = False


def effective_behaviour(
    *,
    fault: bool,
    override: OverrideState,
    calibration: RunningCalibration | None,
    fresh: bool,
    classifier_command: MotorCommand,
) -> Behaviour:
    """The behaviour of the highest-precedence input in force."""
    if fault:
        return Behaviour(classifier_command, "watchdog", hold=True)
    if override == "pressed":
        return Behaviour(MotorCommand.RETRACT_TENDON, "override", hold=False)
    if override == "released":
        return Behaviour(MotorCommand.EXTEND_TENDON, "override", hold=False)
    if calibration is not None:
        if not calibration.fresh:
            return Behaviour(calibration.command, "watchdog", hold=True)
        return Behaviour(calibration.command, "calibration", hold=False)
    if not fresh:
        return Behaviour(classifier_command, "watchdog", hold=True)
    return Behaviour(classifier_command, "classifier", hold=False)
