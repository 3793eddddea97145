"""A calibration that drives the motor through the bridge, and what its silence means: held
after the watchdog timeout, lapsed after ``calibration_lapse_s``."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from orthosis.intents import MotorCommand
from orthosis_services.bus.notice import Notice
from orthosis_services.motor_bridge.motion_limits import SafetySettings


@dataclass
class RunningCalibration:
    """A running calibration: its id, the protocol's command, when it last spoke."""

    calibration_id: str
    command: MotorCommand
    received_ns: int
    fresh: bool = True


class Silence(Enum):
    HOLD = "hold"  # silent longer than the watchdog timeout: the motor holds
    LAPSE = "lapse"  # silent longer than the lapse: the calibration is over


def silence(
    calibration: RunningCalibration, now_ns: int, settings: SafetySettings
) -> tuple[Silence, Notice] | None:
    """What the calibration's silence up to ``now_ns`` calls for, if anything new."""
    silent_ns = now_ns - calibration.received_ns
    if silent_ns > settings.calibration_lapse_ns:
        return Silence.LAPSE, Notice(
            "calibration_lapsed",
            "warning",
            f"no calibration command for {silent_ns / 1e6:.0f} ms: calibration "
            f"{calibration.calibration_id} lapsed, holding",
        )
    if calibration.fresh and silent_ns > settings.watchdog_timeout_ns:
        text = f"holding: no calibration command for {silent_ns / 1e6:.0f} ms"
        return Silence.HOLD, Notice("watchdog_hold", "warning", text, {"clock": "calibration"})
    return None


def started(calibration_id: str) -> Notice:
    return Notice(
        "calibration_started",
        "info",
        f"calibration {calibration_id}: the protocol drives the motor",
        {"calibration_id": calibration_id},
    )


def ended(calibration_id: str) -> Notice:
    return Notice(
        "calibration_ended",
        "info",
        f"calibration {calibration_id} ended: holding until the next fresh intent",
    )
