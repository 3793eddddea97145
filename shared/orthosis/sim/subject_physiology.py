"""The physiology of one simulated stroke subject wearing the orthosis: every per-subject
parameter of the simulator, drawn from one seeded generator. Sizes and the reasoning behind
them are in docs/simulator.md; they were fixed before any method was run on the simulator.

Spatial convention: the armband's eight electrodes sit at angles 0..7 (in electrode
spacings, 45° each) round the forearm; a muscle group is a sum of two Gaussian bumps on
that ring, so the pattern can be evaluated at any (rotated) electrode angle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orthosis.array_types import FloatArray
from orthosis.features.feature_stage import EMG_CHANNELS

CHANNEL_ANGLES = np.arange(EMG_CHANNELS, dtype=np.float64)


def ring_bump(angles: FloatArray, centre: float, spread: float) -> FloatArray:
    """exp(−d²/2σ²) of the circular distance d between ``angles`` (any shape, electrode
    spacings) and ``centre`` on the ring of eight."""
    half = EMG_CHANNELS / 2
    distance = (angles - centre + half) % EMG_CHANNELS - half
    bump: FloatArray = np.exp(-(distance**2) / (2.0 * spread**2))
    return bump


@dataclass(frozen=True)
class MuscleGroup:
    """A forearm muscle group seen by the armband: a main muscle at ``centre`` and a
    neighbour ``secondary_offset`` spacings away with relative weight ``secondary_weight``
    (e.g. extensor digitorum with extensor carpi ulnaris)."""

    centre: float
    spread: float
    secondary_offset: float
    secondary_weight: float

    def pattern(self, angles: FloatArray) -> FloatArray:
        """Activation seen at electrode ``angles`` (…, 8) for unit drive, same shape."""
        main = ring_bump(angles, self.centre, self.spread)
        secondary = ring_bump(angles, self.centre + self.secondary_offset, self.spread)
        result: FloatArray = main + self.secondary_weight * secondary
        return result

    @classmethod
    def draw(cls, rng: np.random.Generator, centre: float) -> MuscleGroup:
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        return cls(
            centre=centre % EMG_CHANNELS,
            spread=float(rng.uniform(0.9, 1.4)),
            secondary_offset=side * float(rng.uniform(1.0, 1.8)),
            secondary_weight=float(rng.uniform(0.2, 0.5)),
        )


@dataclass(frozen=True, eq=False)
class EmgParameters:
    """EMG levels in Myo envelope units. ``floor`` (8,) is electrode-fixed (skin contact,
    amplifier); everything else is muscle, moving with the tissue under the band."""

    extensors: MuscleGroup
    flexors: MuscleGroup
    floor: FloatArray
    rest_flexor_tone: float
    open_amplitude: float
    close_amplitude: float
    open_co_activation: float  # flexor drive per unit extensor drive when opening
    close_co_activation: float  # extensor drive per unit flexor drive when closing
    noise_relative: float
    noise_absolute: float
    activation_time_constant_s: float
    reaction_time_s: float
    reaction_jitter_s: float
    effort_range: tuple[float, float]


@dataclass(frozen=True, eq=False)
class PoseChange:
    """The arm lifted off the table, relative to resting on it: the forearm's muscles shift
    under the band (``rotation_channels``) and change shape (per-channel ``gains`` (8,)),
    and holding the arm up against gravity provokes the flexor synergy (added tone, and more
    flexor co-activation when opening)."""

    rotation_channels: float
    gains: FloatArray
    added_flexor_tone: float
    added_open_co_activation: float

    @classmethod
    def identity(cls) -> PoseChange:
        return cls(0.0, np.ones(EMG_CHANNELS), 0.0, 0.0)


@dataclass(frozen=True, eq=False)
class MotorArtefacts:
    """What a moving motor adds, per full stroke per second of motor speed: EMG (8,) in Myo
    units from the splint's vibration and cable motion at the electrodes, and white noise
    (rad) on the joint angle from the same vibration at the finger IMU."""

    emg_per_speed: FloatArray
    joint_noise_per_speed_rad: float

    @classmethod
    def none(cls) -> MotorArtefacts:
        return cls(np.zeros(EMG_CHANNELS), 0.0)


@dataclass(frozen=True)
class FatigueParameters:
    """Fatigue F = 1 − exp(−W / capacity), W the effort spent (a leaky integral of muscle
    drive, effort-seconds, recovering with ``recovery_time_constant_s``). At F the drive
    reaches (1 − amplitude_loss·F) of its target, and the raw EMG's spectrum compresses:
    lag-one correlation raw_correlation·F of the 200 Hz carrier."""

    capacity_effort_s: float
    recovery_time_constant_s: float
    amplitude_loss: float
    raw_correlation: float


@dataclass(frozen=True)
class HandParameters:
    """The finger (aggregate flexion of the pointer's joints, rad: 0 fully extended) and the
    thumb-tip pressure sensor (N). Our subjects close fully but cannot fully extend
    unaided: voluntary opening only reaches ``rest − open_range``; the retracted tendon
    holds the fingers at ``device_open``."""

    rest_rad: float
    fist_rad: float
    open_range_rad: float
    device_open_rad: float
    compliance_rad: float  # flexion against the retracted tendon at full closing drive
    full_range_drive: float  # drive at which the finger reaches the end of its range
    time_constant_s: float
    joint_noise_rad: float
    pressure_base_n: float
    pressure_stiffness_n_per_rad: float  # tendon force per rad it holds the finger open
    pressure_grip_n: float  # the thumb pressing into its fitting when making a fist
    pressure_noise_n: float


@dataclass(frozen=True)
class MotorParameters:
    """Encoder counts: ``extended`` with the tendon slack, ``retracted`` with the fingers
    pulled open; a speed-limited first-order response to the commanded end."""

    extended_counts: float
    retracted_counts: float
    time_constant_s: float
    max_speed_counts_per_s: float

    @property
    def stroke_counts(self) -> float:
        return self.retracted_counts - self.extended_counts


@dataclass(frozen=True, eq=False)
class SubjectParameters:
    """Everything that makes one simulated subject differ from another (docs/simulator.md).

    ``stretch_reflex`` is flexor drive per full stroke per second of retraction speed.
    """

    emg: EmgParameters
    arm_off_table: PoseChange
    motor_artefacts: MotorArtefacts
    stretch_reflex: float
    fatigue: FatigueParameters
    hand: HandParameters
    motor: MotorParameters

    @classmethod
    def draw(cls, rng: np.random.Generator) -> SubjectParameters:
        """All parameters, always in the same order, whatever effects are later switched
        off: switching one off never changes another."""
        extensor_centre = float(rng.uniform(0.0, EMG_CHANNELS))
        extensors = MuscleGroup.draw(rng, extensor_centre)
        flexor_centre = extensor_centre + EMG_CHANNELS / 2 + float(rng.uniform(-0.7, 0.7))
        flexors = MuscleGroup.draw(rng, flexor_centre)
        reaction = float(rng.uniform(0.35, 0.6))
        emg = EmgParameters(
            extensors=extensors,
            flexors=flexors,
            floor=rng.uniform(6.0, 12.0, EMG_CHANNELS),
            rest_flexor_tone=float(rng.uniform(4.0, 10.0)),
            open_amplitude=float(rng.uniform(40.0, 80.0)),
            close_amplitude=float(rng.uniform(50.0, 100.0)),
            open_co_activation=float(rng.uniform(0.3, 0.6)),
            close_co_activation=float(rng.uniform(0.1, 0.3)),
            noise_relative=float(rng.uniform(0.08, 0.15)),
            noise_absolute=float(rng.uniform(1.0, 2.5)),
            activation_time_constant_s=float(rng.uniform(0.08, 0.15)),
            reaction_time_s=reaction,
            reaction_jitter_s=0.1,
            effort_range=(0.7, 1.0),
        )
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        pose = PoseChange(
            rotation_channels=side * float(rng.uniform(0.2, 0.5)),
            gains=np.exp(0.15 * rng.standard_normal(EMG_CHANNELS)),
            added_flexor_tone=float(rng.uniform(0.05, 0.15)) * emg.close_amplitude,
            added_open_co_activation=float(rng.uniform(0.1, 0.25)),
        )
        mount = extensor_centre + float(rng.uniform(-1.0, 1.0))  # motor on the dorsal splint
        near_mount = ring_bump(CHANNEL_ANGLES, mount, 1.5)
        artefacts = MotorArtefacts(
            emg_per_speed=float(rng.uniform(5.0, 12.0)) * (0.3 + 0.7 * near_mount),
            joint_noise_per_speed_rad=float(rng.uniform(0.01, 0.03)),
        )
        stretch_reflex = float(rng.uniform(0.1, 0.3))
        fatigue = FatigueParameters(
            capacity_effort_s=float(rng.uniform(40.0, 90.0)),
            recovery_time_constant_s=300.0,
            amplitude_loss=float(rng.uniform(0.2, 0.4)),
            raw_correlation=float(rng.uniform(0.3, 0.6)),
        )
        hand = HandParameters(
            rest_rad=float(rng.uniform(0.8, 1.1)),
            fist_rad=float(rng.uniform(1.5, 1.8)),
            open_range_rad=float(rng.uniform(0.15, 0.35)),
            device_open_rad=float(rng.uniform(0.15, 0.3)),
            compliance_rad=float(rng.uniform(0.1, 0.2)),
            full_range_drive=0.6,
            time_constant_s=float(rng.uniform(0.08, 0.15)),
            joint_noise_rad=0.003,
            pressure_base_n=float(rng.uniform(0.2, 0.5)),
            pressure_stiffness_n_per_rad=float(rng.uniform(1.5, 3.0)),
            pressure_grip_n=float(rng.uniform(0.3, 0.8)),
            pressure_noise_n=0.02,
        )
        motor = MotorParameters(
            extended_counts=float(rng.uniform(-40.0, 40.0)),
            retracted_counts=float(rng.uniform(5_300.0, 5_450.0)),
            time_constant_s=float(rng.uniform(0.2, 0.35)),
            max_speed_counts_per_s=5_000.0,
        )
        return cls(emg, pose, artefacts, stretch_reflex, fatigue, hand, motor)
