"""A simple simulated subject wearing the orthosis, for demos and tests: seeded, deterministic
sensor streams (EMG, motor, joint angle, fingertip pressure) and ground-truth labels that
follow the paper's abbreviated protocol or an endless free sequence of holds.

The model, kept small on purpose (the paper's drift — fatigue, arm pose, armband migration —
comes later, in its own module):

- **EMG** (8 channels round the forearm, Myo units): each channel rests at its own level;
  an "open" effort adds an extensor pattern (a bump round a random armband angle) and a
  "close" effort a flexor pattern on the opposite side. Each pattern carries some of the
  antagonist's pattern too — the flexor/extensor co-activation typical after a stroke,
  stronger when opening. A moving motor adds an artefact proportional to its speed.
  Efforts follow the instruction after a reaction time (0.2–0.45 s) with a first-order
  rise (τ ≈ 0.1 s), at a per-hold effort of 70–100 %. The ``"envelope"`` stream is the
  Myo's pre-processed one: 50 Hz, integer values, multiplicative and additive noise. The
  ``"raw"`` stream is 200 Hz int8-range samples whose mean absolute value is that level.
- **Motor** (encoder counts, ≈0 tendon extended … ≈5,400 retracted): it follows the motor
  command that the ground-truth intents give (``orthosis.intents.next_motor_command``),
  about one second later (the experimenter's delay of the paper, 0.8–1.2 s) as a
  speed-limited first-order response (τ 0.2–0.35 s, at most 5,000 counts/s). 100 Hz.
- **Joint angle** (rad of finger flexion, 100 Hz): a flexed rest posture, extended by the
  retracted tendon, flexed further by a close effort, barely extended by an open effort.
- **Fingertip pressure** (N, 100 Hz): the finger pressing on the orthosis, rising with the
  tendon retracted (more so when the subject tries to close against it).

All sensor times lie on one 5 ms grid from the session start, which must fall on the 10 ms
tick grid; every 100 Hz sample is at a tick time, so ``orthosis.features`` aligns them as the
live feature stage does. Per-subject parameters come from ``np.random.default_rng(seed)``;
the script and the noise from their own seeded generators, consumed strictly in time order,
so a session made block by block (``SessionGenerator.next_block``) equals one made at once.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from orthosis.algorithm_config import TICK_PERIOD_NS
from orthosis.features import EMG_CHANNELS, EmgKind, FeatureSpec, SampleStream, assemble_features
from orthosis.intents import INITIAL_MOTOR_COMMAND, Intent, MotorCommand, next_motor_command
from orthosis.recording import Recording

Script = Literal["free", "abbreviated"]

STEP_NS = 5_000_000  # the simulation grid: raw EMG at 200 Hz
STEP_S = STEP_NS / 1e9
_STEPS_PER_TICK = TICK_PERIOD_NS // STEP_NS  # 100 Hz samples every 2nd step
_STEPS_PER_ENVELOPE = 4  # the Myo's envelope stream at 50 Hz
_SCRIPT_CODES: dict[Script, int] = {"free": 1, "abbreviated": 2}
_MOTOR_MAX_SPEED_COUNTS_PER_S = 5_000.0
_RAW_LIMITS = (-128.0, 127.0)


@dataclass(frozen=True, eq=False)
class SubjectParameters:
    """Everything that makes one simulated subject differ from another (see module docstring).

    EMG vectors are (8,) in Myo units; ``motor_artefact_emg`` is added per full stroke per
    second of motor speed.
    """

    rest_emg: NDArray[np.float64]
    open_emg: NDArray[np.float64]
    close_emg: NDArray[np.float64]
    motor_artefact_emg: NDArray[np.float64]
    emg_noise_relative: float
    emg_noise_absolute: float
    activation_time_constant_s: float
    motor_delay_s: float
    motor_time_constant_s: float
    motor_extended_counts: float
    motor_retracted_counts: float
    joint_rest_rad: float
    joint_extension_by_tendon_rad: float
    joint_close_rad: float
    joint_open_rad: float
    joint_time_constant_s: float
    joint_noise_rad: float
    pressure_base_n: float
    pressure_tendon_n: float
    pressure_noise_n: float

    @classmethod
    def draw(cls, rng: np.random.Generator) -> SubjectParameters:
        channels = np.arange(EMG_CHANNELS, dtype=np.float64)
        extensor_centre = rng.uniform(0.0, EMG_CHANNELS)
        flexor_centre = extensor_centre + EMG_CHANNELS / 2 + rng.uniform(-0.7, 0.7)
        spread = rng.uniform(0.9, 1.4)

        def bump(centre: float) -> NDArray[np.float64]:
            distance = np.abs((channels - centre + EMG_CHANNELS / 2) % EMG_CHANNELS - 4)
            profile: NDArray[np.float64] = np.exp(-(distance**2) / (2 * spread**2))
            return profile

        extensors, flexors = bump(extensor_centre), bump(flexor_centre)
        open_gain, close_gain = rng.uniform(40.0, 80.0), rng.uniform(50.0, 100.0)
        open_co_activation, close_co_activation = rng.uniform(0.3, 0.6), rng.uniform(0.1, 0.3)
        return cls(
            rest_emg=rng.uniform(12.0, 25.0, EMG_CHANNELS),
            open_emg=open_gain * (extensors + open_co_activation * flexors),
            close_emg=close_gain * (flexors + close_co_activation * extensors),
            motor_artefact_emg=rng.uniform(2.0, 8.0, EMG_CHANNELS),
            emg_noise_relative=rng.uniform(0.08, 0.15),
            emg_noise_absolute=rng.uniform(1.0, 2.5),
            activation_time_constant_s=rng.uniform(0.08, 0.15),
            motor_delay_s=rng.uniform(0.9, 1.1),
            motor_time_constant_s=rng.uniform(0.2, 0.35),
            motor_extended_counts=rng.uniform(-40.0, 40.0),
            motor_retracted_counts=rng.uniform(5_300.0, 5_450.0),
            joint_rest_rad=rng.uniform(0.7, 1.0),
            joint_extension_by_tendon_rad=rng.uniform(0.5, 0.7),
            joint_close_rad=rng.uniform(0.3, 0.5),
            joint_open_rad=rng.uniform(0.05, 0.15),
            joint_time_constant_s=rng.uniform(0.08, 0.15),
            joint_noise_rad=0.003,
            pressure_base_n=rng.uniform(0.2, 0.5),
            pressure_tendon_n=rng.uniform(1.0, 2.0),
            pressure_noise_n=0.02,
        )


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


@dataclass(frozen=True)
class _Hold:
    """One instruction held from ``start_step``; its effects start after the given delays."""

    start_step: int
    intent: Intent
    reaction_steps: int
    motor_delay_steps: int
    effort: float


class _NoiseTape:
    """Standard normal rows drawn in frames but handed out one at a time, in order."""

    def __init__(self, rng: np.random.Generator, width: int, frame: int = 256) -> None:
        self._rng, self._width, self._frame = rng, width, frame
        self._rows = np.empty((0, width))
        self._next = 0

    def row(self) -> NDArray[np.float64]:
        if self._next == self._rows.shape[0]:
            self._rows, self._next = self._rng.standard_normal((self._frame, self._width)), 0
        self._next += 1
        row: NDArray[np.float64] = self._rows[self._next - 1]
        return row


def _steps(duration_s: float) -> int:
    ticks = round(duration_s * 1e9 / TICK_PERIOD_NS)
    if ticks < 0 or abs(ticks * TICK_PERIOD_NS - duration_s * 1e9) > 1.0:
        raise ValueError(f"duration {duration_s!r} s is not a non-negative multiple of 10 ms")
    return ticks * _STEPS_PER_TICK


def _abbreviated_plan(rng: np.random.Generator) -> list[tuple[Intent, int]]:
    """The abbreviated protocol as (instruction, duration in steps): relax, then three or
    four times open, relax, close, relax (paper, Table I: start tendon extended, relaxing)."""
    plan = [(Intent.RELAX, 2.5, 3.5)]
    for _ in range(int(rng.integers(3, 5))):
        plan += [(Intent.OPEN, 3.5, 4.5), (Intent.RELAX, 2.5, 3.5)]
        plan += [(Intent.CLOSE, 3.5, 4.5), (Intent.RELAX, 2.5, 3.5)]
    return [(intent, _steps(round(rng.uniform(low, high), 2))) for intent, low, high in plan]


def _holds(script: Script, rng: np.random.Generator, motor_delay_s: float) -> Iterator[_Hold]:
    """The endless instruction sequence of ``script``: abbreviated = the protocol, then relax
    for ever (tendon extended); free = random holds of 2–5 s, never the same intent twice."""

    def hold(start: int, intent: Intent) -> _Hold:
        return _Hold(
            start_step=start,
            intent=intent,
            reaction_steps=round(rng.uniform(0.2, 0.45) / STEP_S),
            motor_delay_steps=round((motor_delay_s + rng.uniform(-0.2, 0.2)) / STEP_S),
            effort=rng.uniform(0.7, 1.0),
        )

    start = 0
    if script == "abbreviated":
        for intent, steps in _abbreviated_plan(rng):
            yield hold(start, intent)
            start += steps
        yield hold(start, Intent.RELAX)
        return  # a hold with no successor lasts for ever
    intent = Intent.RELAX
    while True:
        yield hold(start, intent)
        start += _steps(round(rng.uniform(2.0, 5.0), 2))
        others = [other for other in Intent if other != intent]
        intent = others[int(rng.integers(len(others)))]


_FOREVER = _Hold(
    start_step=2**62, intent=Intent.RELAX, reaction_steps=0, motor_delay_steps=0, effort=0.0
)


class SessionGenerator:
    """A session of one subject, produced block after block with its state carried over:
    ``next_block(a)`` then ``next_block(b)`` equals ``next_block(a + b)`` sample for sample."""

    def __init__(
        self,
        parameters: SubjectParameters,
        *,
        seed: int,
        script: Script = "free",
        emg_kind: EmgKind = "envelope",
        start_time_ns: int = 0,
    ) -> None:
        if start_time_ns < 0 or start_time_ns % TICK_PERIOD_NS:
            raise ValueError(f"start_time_ns {start_time_ns} is not a multiple of 10 ms >= 0")
        self.parameters = parameters
        self.script: Script = script
        self.emg_kind: EmgKind = emg_kind
        self.start_time_ns = start_time_ns
        code = _SCRIPT_CODES[script]
        self._holds = _holds(
            script, np.random.default_rng([seed, 1, code]), parameters.motor_delay_s
        )
        # Before the session the subject relaxes with the tendon extended (paper, Table I).
        self._previous = _Hold(0, Intent.RELAX, 0, 0, 0.0)
        self._current = next(self._holds)
        self._upcoming = next(self._holds, _FOREVER)
        self._command_before = INITIAL_MOTOR_COMMAND
        self._command = next_motor_command(self._current.intent, self._command_before)
        self._emg_noise = _NoiseTape(np.random.default_rng([seed, 2, code]), 2 * EMG_CHANNELS)
        self._body_noise = _NoiseTape(np.random.default_rng([seed, 3, code]), 2)
        self._step = 0
        self._open_activation = 0.0
        self._close_activation = 0.0
        self._motor = parameters.motor_extended_counts
        self._motor_velocity = 0.0
        self._joint = parameters.joint_rest_rad

    @property
    def time_ns(self) -> int:
        """Sensor time at which the next block starts."""
        return self.start_time_ns + self._step * STEP_NS

    def next_block(self, duration_s: float) -> SimulatedStreams:
        """The next ``duration_s`` seconds (a multiple of 10 ms) of the session."""
        p = self.parameters
        emg_every = 1 if self.emg_kind == "raw" else _STEPS_PER_ENVELOPE
        emg_times: list[int] = []
        emg_values: list[NDArray[np.float64]] = []
        body_times: list[int] = []
        motor: list[float] = []
        joint: list[float] = []
        pressure: list[float] = []
        labels: list[int] = []
        activation_alpha = 1.0 - math.exp(-STEP_S / p.activation_time_constant_s)
        joint_alpha = 1.0 - math.exp(-STEP_S / p.joint_time_constant_s)
        stroke = p.motor_retracted_counts - p.motor_extended_counts
        for _ in range(_steps(duration_s)):
            while self._step >= self._upcoming.start_step:
                self._next_hold()
            hold, step = self._current, self._step
            time_ns = self.start_time_ns + step * STEP_NS
            tendon = min(max((self._motor - p.motor_extended_counts) / stroke, 0.0), 1.0)
            if step % _STEPS_PER_TICK == 0:
                z = self._body_noise.row()
                body_times.append(time_ns)
                motor.append(float(round(self._motor)))  # an encoder counts whole steps
                joint.append(self._joint + p.joint_noise_rad * float(z[0]))
                push = p.pressure_base_n + p.pressure_tendon_n * tendon * (
                    0.5 + self._close_activation
                )
                pressure.append(max(push + p.pressure_noise_n * float(z[1]), 0.0))
                labels.append(int(hold.intent))
            if step % emg_every == 0:
                emg_times.append(time_ns)
                emg_values.append(self._emg_sample(abs(self._motor_velocity) / stroke))
            self._advance(step - hold.start_step, activation_alpha, joint_alpha, tendon)
            self._step += 1
        ticks = np.array(body_times, dtype=np.int64)
        return SimulatedStreams(
            emg_kind=self.emg_kind,
            emg=SampleStream(
                np.array(emg_times, dtype=np.int64),
                np.array(emg_values, dtype=np.float64).reshape(-1, EMG_CHANNELS),
            ),
            motor=SampleStream(ticks, np.array(motor, dtype=np.float64)),
            joint_angle=SampleStream(ticks.copy(), np.array(joint, dtype=np.float64)),
            pressure=SampleStream(ticks.copy(), np.array(pressure, dtype=np.float64)),
            labels=LabelStream(ticks.copy(), np.array(labels, dtype=np.int8)),
        )

    def _next_hold(self) -> None:
        self._previous, self._current = self._current, self._upcoming
        self._upcoming = next(self._holds, _FOREVER)
        self._command_before = self._command
        self._command = next_motor_command(self._current.intent, self._command_before)

    def _emg_sample(self, strokes_per_s: float) -> NDArray[np.float64]:
        p = self.parameters
        level = (
            p.rest_emg
            + p.open_emg * self._open_activation
            + p.close_emg * self._close_activation
            + p.motor_artefact_emg * strokes_per_s
        )
        z = self._emg_noise.row()
        if self.emg_kind == "raw":
            # Zero-mean samples whose mean absolute value is half the level (|N(0, σ)| has
            # mean σ·sqrt(2/π)), in the Myo's int8 range.
            carrier = np.round(0.5 * level * math.sqrt(math.pi / 2) * z[:EMG_CHANNELS])
            raw: NDArray[np.float64] = np.clip(carrier, *_RAW_LIMITS)
            return raw
        sigma = p.emg_noise_relative  # log-normal with mean 1: the level is the mean
        noisy = level * np.exp(sigma * z[:EMG_CHANNELS] - sigma**2 / 2)
        envelope: NDArray[np.float64] = np.maximum(
            np.round(noisy + p.emg_noise_absolute * z[EMG_CHANNELS:]), 0.0
        )
        return envelope

    def _advance(
        self, since: int, activation_alpha: float, joint_alpha: float, tendon: float
    ) -> None:
        """Advance the muscles, the finger and the motor by one step."""
        p, hold = self.parameters, self._current
        muscle = hold if since >= hold.reaction_steps else self._previous
        command = self._command if since >= hold.motor_delay_steps else self._command_before
        open_target = muscle.effort if muscle.intent == Intent.OPEN else 0.0
        close_target = muscle.effort if muscle.intent == Intent.CLOSE else 0.0
        self._open_activation += (open_target - self._open_activation) * activation_alpha
        self._close_activation += (close_target - self._close_activation) * activation_alpha
        joint_target = (
            p.joint_rest_rad
            - p.joint_extension_by_tendon_rad * tendon
            + p.joint_close_rad * self._close_activation * (1.0 - 0.6 * tendon)
            - p.joint_open_rad * self._open_activation * (1.0 - tendon)
        )
        self._joint += (joint_target - self._joint) * joint_alpha
        target = (
            p.motor_retracted_counts
            if command == MotorCommand.RETRACT_TENDON
            else p.motor_extended_counts
        )
        limit = _MOTOR_MAX_SPEED_COUNTS_PER_S
        velocity = min(max((target - self._motor) / p.motor_time_constant_s, -limit), limit)
        self._motor += velocity * STEP_S
        self._motor_velocity = velocity


class SimulatedSubject:
    """One simulated subject; its parameters are drawn from ``np.random.default_rng(seed)``."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.parameters = SubjectParameters.draw(np.random.default_rng(seed))

    @property
    def abbreviated_duration_s(self) -> float:
        """Length of this subject's abbreviated protocol (the script is seeded: always equal)."""
        rng = np.random.default_rng([self.seed, 1, _SCRIPT_CODES["abbreviated"]])
        return sum(steps for _, steps in _abbreviated_plan(rng)) * STEP_S

    def generator(
        self, *, start_time_ns: int = 0, script: Script = "free", emg_kind: EmgKind = "envelope"
    ) -> SessionGenerator:
        """A session to be produced block by block (``next_block``), e.g. for streaming."""
        return SessionGenerator(
            self.parameters,
            seed=self.seed,
            script=script,
            emg_kind=emg_kind,
            start_time_ns=start_time_ns,
        )

    def session(
        self,
        duration_s: float,
        *,
        start_time_ns: int = 0,
        script: Script = "free",
        emg_kind: EmgKind = "envelope",
    ) -> SimulatedStreams:
        """The first ``duration_s`` seconds of a session, at once."""
        generator = self.generator(start_time_ns=start_time_ns, script=script, emg_kind=emg_kind)
        return generator.next_block(duration_s)


def streams_to_recording(streams: SimulatedStreams, name: str) -> Recording:
    """Labelled features of every modality through ``orthosis.features.assemble_features``,
    the feature stage the live standardiser runs."""
    spec = FeatureSpec(emg_kind=streams.emg_kind, motor=True, joint_angle=True, pressure=True)
    features, tick_times = assemble_features(
        spec,
        streams.emg,
        motor=streams.motor,
        joint_angle=streams.joint_angle,
        pressure=streams.pressure,
    )
    positions = np.searchsorted(streams.labels.tick_times_ns, tick_times)
    return Recording(
        name=name,
        tick_time_ns=tick_times,
        features=features,
        feature_names=spec.feature_names,
        labels=streams.labels.intents[positions].copy(),
    )


def calibration_recording(seed: int, *, emg_kind: EmgKind = "envelope") -> Recording:
    """Subject ``seed``'s abbreviated protocol as a labelled recording, ready for
    ``orthosis.methods.train``."""
    subject = SimulatedSubject(seed)
    streams = subject.session(
        subject.abbreviated_duration_s, script="abbreviated", emg_kind=emg_kind
    )
    return streams_to_recording(streams, f"simulated-s{seed}-abbreviated")
