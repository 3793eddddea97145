"""The simulator's sources of concept drift and artefact, each of which can be switched off
(``SimulatorEffects``), and the per-recording armband placement (device re-seat and
migration). Forms and sizes, with the reasoning, are in docs/simulator.md.

Switching an effect off zeroes its parameters after they were drawn, so the random draws —
and therefore every other effect and all the noise — stay exactly the same.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict

from orthosis.array_types import FloatArray
from orthosis.features.feature_stage import EMG_CHANNELS
from orthosis.sim.subject_physiology import (
    EmgParameters,
    FatigueParameters,
    MotorArtefacts,
    PoseChange,
    SubjectParameters,
)


class SimulatorEffects(BaseModel):
    """Which effects the simulated subject shows; all on by default."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    co_activation: bool = True  # abnormal flexor/extensor co-activation (stroke)
    arm_pose: bool = True  # sudden shift when the arm leaves the table
    motor_artefacts: bool = True  # EMG and IMU artefacts while the motor moves
    stretch_reflex: bool = True  # flexor reflex when the tendon stretches the flexors
    fatigue: bool = True  # gradual amplitude loss and spectral compression
    armband_migration: bool = True  # slow rotation of the band during a recording
    device_reseat: bool = True  # small rotation and gain change between recordings

    @classmethod
    def none(cls) -> SimulatorEffects:
        """Every effect off: a stationary subject with only sensor noise."""
        return cls(**dict.fromkeys(cls.model_fields, False))

    @classmethod
    def only(cls, *names: str) -> SimulatorEffects:
        """Only the named effects on (``ValueError`` for an unknown name)."""
        unknown = sorted(set(names) - set(cls.model_fields))
        if unknown:
            raise ValueError(f"unknown simulator effects {unknown}; choose from {cls.names()}")
        return cls(**{name: name in names for name in cls.model_fields})

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(cls.model_fields)


def subject_with_effects(
    parameters: SubjectParameters, effects: SimulatorEffects
) -> SubjectParameters:
    """``parameters`` with the parameters of every switched-off effect zeroed."""
    emg: EmgParameters = parameters.emg
    pose: PoseChange = parameters.arm_off_table
    if not effects.co_activation:
        emg = dataclasses.replace(emg, open_co_activation=0.0, close_co_activation=0.0)
        pose = dataclasses.replace(pose, added_open_co_activation=0.0)
    if not effects.arm_pose:
        pose = PoseChange.identity()
    fatigue: FatigueParameters = parameters.fatigue
    if not effects.fatigue:
        fatigue = dataclasses.replace(fatigue, amplitude_loss=0.0, raw_correlation=0.0)
    artefacts = parameters.motor_artefacts if effects.motor_artefacts else MotorArtefacts.none()
    return dataclasses.replace(
        parameters,
        emg=emg,
        arm_off_table=pose,
        motor_artefacts=artefacts,
        stretch_reflex=parameters.stretch_reflex if effects.stretch_reflex else 0.0,
        fatigue=fatigue,
    )


@dataclass(frozen=True, eq=False)
class Placement:
    """Where the armband sits during one recording.

    Re-seat: a fixed rotation (electrode spacings) and per-channel contact gains (8,) for
    the whole recording. Migration: the band then slides round the forearm towards
    ``migration_channels`` more, approaching it exponentially with
    ``migration_time_constant_s`` (it settles where friction holds it).
    """

    seat_rotation_channels: float
    seat_gains: FloatArray
    migration_channels: float
    migration_time_constant_s: float

    @classmethod
    def draw(cls, rng: np.random.Generator, effects: SimulatorEffects) -> Placement:
        rotation = float(np.clip(0.2 * rng.standard_normal(), -0.5, 0.5))
        gains = np.exp(0.1 * rng.standard_normal(EMG_CHANNELS))
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        migration = side * float(rng.uniform(0.1, 0.4))
        time_constant = float(rng.uniform(60.0, 180.0))
        if not effects.device_reseat:
            rotation, gains = 0.0, np.ones(EMG_CHANNELS)
        if not effects.armband_migration:
            migration = 0.0
        return cls(rotation, gains, migration, time_constant)

    def rotation_at(self, seconds: FloatArray) -> FloatArray:
        """Band rotation (electrode spacings) at ``seconds`` from the recording start (n,)."""
        settled = 1.0 - np.exp(-seconds / self.migration_time_constant_s)
        rotation: FloatArray = self.seat_rotation_channels + self.migration_channels * settled
        return rotation


def fatigue_level(effort_spent: FloatArray, fatigue: FatigueParameters) -> FloatArray:
    """F in [0, 1) from the effort spent W (effort-seconds), any shape."""
    level: FloatArray = 1.0 - np.exp(-effort_spent / fatigue.capacity_effort_s)
    return level
