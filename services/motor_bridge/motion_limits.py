"""The motor bridge's safety settings and the motion limits every motor reading is checked
against: pure values, no state."""

from __future__ import annotations

from dataclasses import dataclass

from orthosis_services.motor_bridge.motor_driver import MotorReading


@dataclass(frozen=True)
class SafetySettings:
    watchdog_timeout_s: float = 0.1
    calibration_lapse_s: float = 2.0
    # Refuse an intent that comes before the device's first feature tick: its age by the
    # host's clock cannot be told yet. A bridge driving a real motor sets it: one restarted
    # in a CI soak took a 560 ms-old intent, its first, as fresh (a feature 9 ms later showed
    # the next one 544 ms old). Off for a simulated motor and for tests that send intents alone.
    intent_needs_a_feature: bool = False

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
