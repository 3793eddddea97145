"""A simulated subject performing a sequence of protocol steps: the sensor streams of the
session, produced block by block on a 5 ms grid with every piece of state carried over, so
that ``next_block(a)`` then ``next_block(b)`` equals ``next_block(a + b)`` sample for sample.

Each block is computed as whole arrays: linear first-order dynamics (muscle activation,
finger, effort spent) run through ``scipy.signal.lfilter`` with its final state carried,
and the two non-linear pieces (the speed-limited motor, the fatigue-dependent colour of raw
EMG) are short scalar loops. Rates: raw EMG 200 Hz, the Myo's envelope 50 Hz, motor, joint
angle, pressure and labels 100 Hz, all on the tick grid of the session start.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis.array_types import FloatArray
from orthosis.features.feature_stage import EMG_CHANNELS, EmgKind, SampleStream
from orthosis.intents import Intent, MotorCommand
from orthosis.protocols import ProtocolStep
from orthosis.sim.drift_effects import Placement, fatigue_level
from orthosis.sim.linear_filter import LinearFilter, first_order
from orthosis.sim.subject_physiology import CHANNEL_ANGLES, SubjectParameters

STEP_NS = 5_000_000  # the simulation grid: raw EMG at 200 Hz
STEP_S = STEP_NS / 1e9
STEPS_PER_TICK = TICK_PERIOD_NS // STEP_NS  # 100 Hz samples every 2nd step
STEPS_PER_ENVELOPE = 4  # the Myo's envelope stream at 50 Hz
RAW_LIMITS = (-128.0, 127.0)
_FOREVER = 2**62

MotorControl = Literal["script", "device"]
"""Who moves the motor: the script's experimenter (open loop, as in the paper's calibration
recordings), or the device's controller through ``SessionGenerator.drive_motor`` (closed
loop: the tendon goes where the motor bridge, the firmware or the button send it)."""

MotorDrive = Literal["extend", "retract", "hold"]
"""What the device's position controller does: approach an end position, or stop in place."""


@dataclass(frozen=True, eq=False)
class LabelStream:
    """Ground truth on the tick grid: ``tick_times_ns`` (n,) int64, ``intents`` (n,) int8."""

    tick_times_ns: NDArray[np.int64]
    intents: NDArray[np.int8]


@dataclass(frozen=True, eq=False)
class SimulatedStreams:
    """One stretch of a session. ``emg``: times (n,) int64, values (n, 8) float64 of kind
    ``emg_kind``; ``motor``, ``joint_angle``, ``pressure``: times (m,) int64, values (m,)."""

    emg_kind: EmgKind
    emg: SampleStream
    motor: SampleStream
    joint_angle: SampleStream
    pressure: SampleStream
    labels: LabelStream


def duration_steps(duration_s: float) -> int:
    """Simulation steps in ``duration_s``, which must be a multiple of 10 ms."""
    ticks = round(duration_s * 1e9 / TICK_PERIOD_NS)
    if ticks < 0 or abs(ticks * TICK_PERIOD_NS - duration_s * 1e9) > 1.0:
        raise ValueError(f"duration {duration_s!r} s is not a non-negative multiple of 10 ms")
    return ticks * STEPS_PER_TICK


@dataclass(frozen=True)
class _Performed:
    """A protocol step as this subject performs it, in simulation steps from the start: the
    muscles switch to the instruction's drive after a reaction time, the motor to its
    commanded end when the experimenter sends the command."""

    start: int
    end: int
    label: int
    arm_off_table: bool
    muscle_switch: int
    open_drive: float
    close_drive: float
    motor_switch: int | None
    retract: bool


def _in_force(
    steps: FloatArray | NDArray[np.int64], times: list[int], values: FloatArray, carried: float
) -> FloatArray:
    """The value of the latest event with time ≤ each step, ``carried`` before the first."""
    if not times:
        return np.full(steps.shape[0], carried)
    position = np.searchsorted(np.asarray(times, dtype=np.int64), steps, side="right") - 1
    result: FloatArray = np.where(position >= 0, values[np.maximum(position, 0)], carried)
    return result


class SessionGenerator:
    """One recording of a subject performing ``steps`` (finite: the last step then holds for
    ever; or endless). ``parameters`` already have the switched-off effects removed."""

    def __init__(
        self,
        parameters: SubjectParameters,
        steps: Iterable[ProtocolStep],
        *,
        placement: Placement,
        seed: Sequence[int],
        emg_kind: EmgKind = "envelope",
        start_time_ns: int = 0,
        motor_control: MotorControl = "script",
    ) -> None:
        if start_time_ns < 0 or start_time_ns % TICK_PERIOD_NS:
            raise ValueError(f"start_time_ns {start_time_ns} is not a multiple of 10 ms >= 0")
        self.parameters = parameters
        self.placement = placement
        self.emg_kind: EmgKind = emg_kind
        self.start_time_ns = start_time_ns
        self._steps: Iterator[ProtocolStep] = iter(steps)
        self._performance = np.random.default_rng([*seed, 1])
        self._emg_noise = np.random.default_rng([*seed, 2])
        self._body_noise = np.random.default_rng([*seed, 3])
        self._pending: deque[_Performed] = deque()
        self._exhausted = False
        self._step = 0
        # Before the session the subject relaxes with the tendon extended (paper, Table I).
        self._drives = (0.0, 0.0)
        self._retract = False
        self.motor_control: MotorControl = motor_control
        self._device_drive: MotorDrive = "hold"  # a device powers up holding its motor
        p = parameters
        self._open = first_order(p.emg.activation_time_constant_s, 0.0, STEP_S)
        self._close = first_order(p.emg.activation_time_constant_s, 0.0, STEP_S)
        self._effort = LinearFilter(
            math.exp(-STEP_S / p.fatigue.recovery_time_constant_s), STEP_S, 0.0
        )
        self._finger = first_order(p.hand.time_constant_s, p.hand.rest_rad, STEP_S)
        self._motor_position = p.motor.extended_counts
        self._motor_velocity = 0.0
        self._carrier = np.zeros(EMG_CHANNELS)

    @property
    def motor_position_counts(self) -> float:
        """The encoder's position at ``time_ns`` (not rounded)."""
        return self._motor_position

    def drive_motor(self, drive: MotorDrive) -> None:
        """With ``motor_control="device"``: what the motor does from the next block on."""
        if self.motor_control != "device":
            raise ValueError("drive_motor needs motor_control='device'; the script moves this one")
        self._device_drive = drive

    @property
    def time_ns(self) -> int:
        """Sensor time at which the next block starts."""
        return self.start_time_ns + self._step * STEP_NS

    def _perform(self, step: ProtocolStep) -> _Performed:
        emg = self.parameters.emg
        rng = self._performance
        jitter = emg.reaction_jitter_s
        reaction = float(rng.uniform(emg.reaction_time_s - jitter, emg.reaction_time_s + jitter))
        effort = float(rng.uniform(*emg.effort_range))
        start, end = step.start_ns // STEP_NS, step.end_ns // STEP_NS
        motor_time = step.motor_time_ns
        return _Performed(
            start=start,
            end=end,
            label=int(step.label),
            arm_off_table=not step.condition.arm_on_table,
            # A cue shorter than the reaction time is still obeyed, just before the next.
            muscle_switch=min(start + round(reaction / STEP_S), end - 1),
            open_drive=effort if step.instruction == Intent.OPEN else 0.0,
            close_drive=effort if step.instruction == Intent.CLOSE else 0.0,
            motor_switch=None if motor_time is None else motor_time // STEP_NS,
            retract=step.motor_command == MotorCommand.RETRACT_TENDON,
        )

    def _fill(self, first: int, stop: int) -> list[_Performed]:
        """The performed steps in force anywhere in [first, stop), oldest first."""
        while not self._exhausted and (not self._pending or self._pending[-1].start < stop):
            step = next(self._steps, None)
            if step is None:
                self._exhausted = True
                if not self._pending:
                    raise ValueError("a simulated session needs at least one protocol step")
                self._pending[-1] = dataclasses.replace(self._pending[-1], end=_FOREVER)
            else:
                self._pending.append(self._perform(step))
        while len(self._pending) > 1 and self._pending[0].end <= first:
            self._pending.popleft()
        return [p for p in self._pending if p.start < stop]

    def follow(self, step: ProtocolStep) -> None:
        """Live cue-following: the subject performs ``step`` from its ``start_ns`` (session
        time, on the 10 ms grid, not before ``time_ns``) until the next ``follow``. The script
        given at construction is dropped from that time on; what the subject had planned but
        not yet begun (a reaction, a motor command) is cancelled, as a new cue cancels it."""
        if step.start_ns % TICK_PERIOD_NS or step.start_ns < self.time_ns - self.start_time_ns:
            raise ValueError(
                f"step start {step.start_ns} ns is off the 10 ms grid or before the next "
                f"block ({self.time_ns - self.start_time_ns} ns)"
            )
        start = step.start_ns // STEP_NS
        self._fill(self._step, start + 1)
        self._steps, self._exhausted = iter(()), True
        while self._pending and self._pending[-1].start >= start:
            self._pending.pop()
        if self._pending:
            cut = self._pending[-1]
            self._pending[-1] = dataclasses.replace(
                cut,
                end=start,
                # -1: never applied (events before the next block are not looked at again).
                muscle_switch=cut.muscle_switch if cut.muscle_switch < start else -1,
                motor_switch=(
                    cut.motor_switch
                    if cut.motor_switch is not None and cut.motor_switch < start
                    else None
                ),
            )
        self._pending.append(dataclasses.replace(self._perform(step), end=_FOREVER))

    def next_block(self, duration_s: float) -> SimulatedStreams:
        """The next ``duration_s`` seconds (a multiple of 10 ms) of the session."""
        n = duration_steps(duration_s)
        first = self._step
        steps = np.arange(first, first + n, dtype=np.int64)
        performed = self._fill(first, first + n) if n else []
        self._step += n
        return self._block(steps, performed)

    def _block(self, steps: NDArray[np.int64], performed: list[_Performed]) -> SimulatedStreams:
        p = self.parameters
        n = steps.shape[0]
        if n:
            starts = np.array([x.start for x in performed], dtype=np.int64)
            current = np.searchsorted(starts, steps, side="right") - 1
            labels = np.array([x.label for x in performed], dtype=np.int8)[current]
            off_table = np.array([x.arm_off_table for x in performed])[current]
        else:
            labels, off_table = np.empty(0, dtype=np.int8), np.empty(0, dtype=bool)
        open_a, close_a, motor_targets = self._drive_and_motor_targets(steps, performed)
        effort = self._effort.run(open_a + close_a)
        # Fatigue lowers the drive the subject reaches (paper: stroke subjects tire fast).
        fatigue = fatigue_level(effort, p.fatigue)
        strength = 1.0 - p.fatigue.amplitude_loss * fatigue
        open_a, close_a = open_a * strength, close_a * strength
        position, velocity = self._run_motor(motor_targets)
        stroke = p.motor.stroke_counts
        tendon = np.clip((position - p.motor.extended_counts) / stroke, 0.0, 1.0)
        speed = velocity / stroke  # full strokes per second, positive while retracting
        hand = p.hand
        # The finger reaches the end of its voluntary range well before full drive.
        closing = np.minimum(close_a / hand.full_range_drive, 1.0)
        opening = np.minimum(open_a / hand.full_range_drive, 1.0)
        voluntary = (
            hand.rest_rad
            + (hand.fist_rad - hand.rest_rad) * closing
            - hand.open_range_rad * opening
        )
        # The retracted tendon holds the finger open; closing only flexes it by the slack.
        held_open = hand.device_open_rad + hand.compliance_rad * close_a
        limit = hand.fist_rad * (1.0 - tendon) + held_open * tendon
        joint = self._finger.run(np.minimum(voluntary, limit))
        pressure = (
            hand.pressure_base_n
            + hand.pressure_stiffness_n_per_rad * tendon * np.maximum(voluntary - joint, 0.0)
            + hand.pressure_grip_n * close_a * (1.0 - tendon)
        )
        ticks = steps % STEPS_PER_TICK == 0
        z = self._body_noise.standard_normal((int(ticks.sum()), 2))
        tick_times = self.start_time_ns + steps[ticks] * STEP_NS
        vibration = p.motor_artefacts.joint_noise_per_speed_rad * np.abs(speed[ticks])
        joint_noise = hand.joint_noise_rad + vibration
        every = 1 if self.emg_kind == "raw" else STEPS_PER_ENVELOPE
        sampled = steps % every == 0
        level = self._emg_level(
            steps[sampled],
            open_a[sampled],
            close_a[sampled],
            off_table[sampled],
            speed[sampled],
        )
        emg = self._emg_samples(level, fatigue[sampled])
        return SimulatedStreams(
            emg_kind=self.emg_kind,
            emg=SampleStream(self.start_time_ns + steps[sampled] * STEP_NS, emg),
            motor=SampleStream(tick_times, np.round(position[ticks])),  # whole encoder counts
            joint_angle=SampleStream(tick_times.copy(), joint[ticks] + joint_noise * z[:, 0]),
            pressure=SampleStream(
                tick_times.copy(),
                np.maximum(pressure[ticks] + hand.pressure_noise_n * z[:, 1], 0.0),
            ),
            labels=LabelStream(tick_times.copy(), labels[ticks]),
        )

    def _drive_and_motor_targets(
        self, steps: NDArray[np.int64], performed: list[_Performed]
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Muscle activations (n,) and the motor's target position (n,), NaN to hold."""
        if steps.shape[0] == 0:
            return np.empty(0), np.empty(0), np.empty(0)
        first, stop = int(steps[0]), int(steps[-1]) + 1
        # Events before ``first`` were applied in earlier blocks; their result is carried.
        muscle = [x for x in performed if first <= x.muscle_switch < stop]
        times = [x.muscle_switch for x in muscle]
        opens = np.array([x.open_drive for x in muscle])
        closes = np.array([x.close_drive for x in muscle])
        open_target = _in_force(steps, times, opens, self._drives[0])
        close_target = _in_force(steps, times, closes, self._drives[1])
        self._drives = (float(open_target[-1]), float(close_target[-1]))
        activations = self._open.run(open_target), self._close.run(close_target)
        p = self.parameters.motor
        if self.motor_control == "device":
            target = {"extend": p.extended_counts, "retract": p.retracted_counts}.get(
                self._device_drive, math.nan
            )
            return *activations, np.full(steps.shape[0], target)
        motor = [
            (x.motor_switch, float(x.retract))
            for x in performed
            if x.motor_switch is not None and first <= x.motor_switch < stop
        ]
        retract_values = np.array([value for _, value in motor])
        retract_times = [time for time, _ in motor]
        retract = _in_force(steps, retract_times, retract_values, float(self._retract)) > 0.5
        self._retract = bool(retract[-1])
        targets = np.where(retract, p.retracted_counts, p.extended_counts)
        return *activations, targets

    def _run_motor(self, targets: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Encoder position (n,) and the velocity that brought it there (n,), counts/s: the
        position controller's speed-limited first-order approach to each step's target;
        a NaN target stops the motor where it is (held)."""
        motor = self.parameters.motor
        n = targets.shape[0]
        positions, velocities = np.empty(n), np.empty(n)
        position, velocity = self._motor_position, self._motor_velocity
        limit, tau = motor.max_speed_counts_per_s, motor.time_constant_s
        for i, target in enumerate(targets.tolist()):
            positions[i], velocities[i] = position, velocity
            if math.isnan(target):
                velocity = 0.0
                continue
            velocity = min(max((target - position) / tau, -limit), limit)
            position += velocity * STEP_S
        self._motor_position, self._motor_velocity = position, velocity
        return positions, velocities

    def _emg_level(
        self,
        steps: NDArray[np.int64],
        open_a: FloatArray,
        close_a: FloatArray,
        off_table: NDArray[np.bool_],
        speed: FloatArray,
    ) -> FloatArray:
        """Noise-free EMG level (m, 8) in Myo units at the sampled steps (m,)."""
        p = self.parameters
        emg, pose = p.emg, p.arm_off_table
        off = off_table.astype(np.float64)
        rotation = (
            self.placement.rotation_at(steps.astype(np.float64) * STEP_S)
            + pose.rotation_channels * off
        )
        # The band turned by δ puts electrode c over the tissue formerly at angle c − δ.
        angles = CHANNEL_ANGLES[None, :] - rotation[:, None]
        extensors, flexors = emg.extensors.pattern(angles), emg.flexors.pattern(angles)
        open_co = emg.open_co_activation + pose.added_open_co_activation * off
        reflex = p.stretch_reflex * np.maximum(speed, 0.0)  # only while the flexors stretch
        flexor_drive = (
            emg.rest_flexor_tone
            + pose.added_flexor_tone * off
            + emg.close_amplitude * (close_a + reflex)
            + emg.open_amplitude * open_co * open_a
        )
        extensor_drive = (
            emg.open_amplitude * open_a + emg.close_amplitude * emg.close_co_activation * close_a
        )
        tissue = flexor_drive[:, None] * flexors + extensor_drive[:, None] * extensors
        pose_gains = np.where(off[:, None] > 0, pose.gains[None, :], 1.0)
        gains = self.placement.seat_gains[None, :] * pose_gains
        artefact = p.motor_artefacts.emg_per_speed[None, :] * np.abs(speed)[:, None]
        level: FloatArray = gains * tissue + emg.floor[None, :] + artefact
        return level

    def _emg_samples(self, level: FloatArray, fatigue: FloatArray) -> FloatArray:
        """Myo samples (m, 8) around ``level``: envelope or raw, integers as the Myo sends."""
        emg = self.parameters.emg
        m = level.shape[0]
        if self.emg_kind == "raw":
            carrier = self._colour(self._emg_noise.standard_normal((m, EMG_CHANNELS)), fatigue)
            # Zero-mean samples whose mean absolute value is half the level (|N(0, σ)| has
            # mean σ·sqrt(2/π)), in the Myo's int8 range.
            scaled = np.round(0.5 * level * math.sqrt(math.pi / 2) * carrier)
            raw: FloatArray = np.clip(scaled, *RAW_LIMITS)
            return raw
        z = self._emg_noise.standard_normal((m, 2 * EMG_CHANNELS))
        sigma = emg.noise_relative  # log-normal with mean 1: the level is the mean
        noisy = level * np.exp(sigma * z[:, :EMG_CHANNELS] - sigma**2 / 2)
        additive = emg.noise_absolute * z[:, EMG_CHANNELS:]
        envelope: FloatArray = np.maximum(np.round(noisy + additive), 0.0)
        return envelope

    def _colour(self, white: FloatArray, fatigue: FloatArray) -> FloatArray:
        """Unit-variance AR(1) carrier with lag-one correlation ρ = raw_correlation·F: a
        fatigued muscle's spectrum shifts to lower frequencies."""
        rho = self.parameters.fatigue.raw_correlation * fatigue
        if not np.any(rho):
            self._carrier = white[-1].copy() if white.shape[0] else self._carrier
            return white
        scale = np.sqrt(1.0 - rho**2)
        out = np.empty_like(white)
        carrier = self._carrier
        for i in range(white.shape[0]):
            carrier = rho[i] * carrier + scale[i] * white[i]
            out[i] = carrier
        self._carrier = carrier
        return out
