"""The interface a motor driver implements, and a simulated tendon motor.

Encoder counts follow the lab's orthosis: about 0 with the tendon extended (slack, fingers
free to flex) and about 5,400 fully retracted (fingers pulled open), within −110 … 5,450.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from orthosis.intents import MotorCommand


@dataclass(frozen=True)
class MotorReading:
    position_counts: float
    velocity_counts_per_s: float


class MotorDriver(Protocol):
    """What the motor bridge needs from a motor. Calls come from one thread only.

    ``update`` is called every loop of the bridge with the bridge's monotonic clock: a simulated
    motor advances its dynamics to that time, a real driver may poll its hardware there.
    """

    def command(self, command: MotorCommand) -> None:
        """Move toward the end position of ``command`` (retracted or extended), within limits."""

    def hold(self) -> None:
        """Stop where the motor is and keep that position."""

    def read(self) -> MotorReading:
        """The latest position and velocity."""

    def update(self, now_ns: int) -> None:
        """Advance to ``now_ns`` (monotonic nanoseconds)."""

    @property
    def connected(self) -> bool:
        """Whether the driver reaches the motor; when not, the motor's state is unknown."""

    def close(self) -> None:
        """Release the hardware (the bridge is stopping)."""


@dataclass(frozen=True)
class TendonDynamics:
    """Parameters of ``SimulatedMotor``: a first-order approach to the target position with a
    speed limit. With the defaults a full stroke takes about 1 s (the paper's motor moves about
    one second after the verbal command; the lab's recordings show 1–2 s)."""

    extended_position_counts: float = 0.0
    retracted_position_counts: float = 5_400.0
    min_position_counts: float = -110.0
    max_position_counts: float = 5_450.0
    max_speed_counts_per_s: float = 5_000.0
    time_constant_s: float = 0.15

    def __post_init__(self) -> None:
        if not self.min_position_counts <= self.max_position_counts:
            raise ValueError(
                f"min_position_counts {self.min_position_counts} exceeds "
                f"max_position_counts {self.max_position_counts}"
            )
        if self.max_speed_counts_per_s <= 0 or self.time_constant_s <= 0:
            raise ValueError("max_speed_counts_per_s and time_constant_s must be positive")

    def clamp(self, position_counts: float) -> float:
        return min(max(position_counts, self.min_position_counts), self.max_position_counts)

    def target_of(self, command: MotorCommand) -> float:
        if command == MotorCommand.RETRACT_TENDON:
            return self.clamp(self.retracted_position_counts)
        return self.clamp(self.extended_position_counts)


class SimulatedMotor:
    """A tendon motor stepped by explicit time (no clock inside).

    Dynamics: velocity = clamp((target − position) / τ, ±v_max). The trajectory is computed in
    closed form, so advancing by one large step or many small ones gives the same position —
    the simulation does not depend on how often the bridge loops. Positions stay within the
    position limits because the target is clamped and the approach never overshoots.
    """

    def __init__(
        self,
        dynamics: TendonDynamics | None = None,
        *,
        start_ns: int = 0,
        position_counts: float | None = None,
    ) -> None:
        self.dynamics = dynamics if dynamics is not None else TendonDynamics()
        start = (
            self.dynamics.extended_position_counts if position_counts is None else position_counts
        )
        self._position = self.dynamics.clamp(start)
        self._velocity = 0.0
        self._target: float | None = None  # None: holding in place
        self._time_ns = start_ns

    @property
    def connected(self) -> bool:
        return True  # in process: nothing to unplug

    def close(self) -> None:
        """Nothing to release."""

    def command(self, command: MotorCommand) -> None:
        self._target = self.dynamics.target_of(command)

    def hold(self) -> None:
        self._target = None
        self._velocity = 0.0

    def read(self) -> MotorReading:
        return MotorReading(self._position, self._velocity)

    def update(self, now_ns: int) -> None:
        dt_s = (now_ns - self._time_ns) / 1e9
        if dt_s < 0:
            raise ValueError(f"time went backwards: {now_ns} < {self._time_ns}")
        self._time_ns = now_ns
        if self._target is not None and dt_s > 0:
            self._position, self._velocity = self._advance(self._position, self._target, dt_s)

    def _advance(self, position: float, target: float, dt_s: float) -> tuple[float, float]:
        tau, v_max = self.dynamics.time_constant_s, self.dynamics.max_speed_counts_per_s
        error = target - position
        direction = math.copysign(1.0, error)
        knee = v_max * tau  # beyond this distance the speed limit binds
        if abs(error) > knee:
            linear_s = (abs(error) - knee) / v_max
            if dt_s <= linear_s:
                return position + direction * v_max * dt_s, direction * v_max
            dt_s -= linear_s
            error = direction * knee
        error *= math.exp(-dt_s / tau)
        return target - error, error / tau
