"""What a closed-loop run of the functional task is scored by: motor-command accuracy (the
offline evaluator's metric, on the commands the device was sent), the response latency from
each intent onset to tendon motion, spurious motions against the intent, and completed
handovers. Pure functions of per-tick arrays; the run itself is ``orthosis trial``'s.

Definitions (all on the 100 Hz tick grid; docs/results.md, "The online functional task"):

- **True command**: the ground-truth intents turned into motor commands by the paper's rule
  (``orthosis.intents.motor_commands``). An *intent onset* is a tick where it changes: the
  label turned to open with the tendon meant to be extended, or to close with it meant to be
  retracted. A label change that keeps the command (open after open) asks for no motion.
- **Tendon motion**: a run of ticks that starts where the encoder moved at least
  ``MOTION_THRESHOLD_COUNTS`` since the previous tick and lasts while it keeps moving that
  way by at least ``CONTINUE_COUNTS`` per tick — toward the retracted end (the hand
  opening) or the extended end (closing). A stroke with its slow approach to the end is one
  motion.
- **Response latency**: from an onset to the first tick, before the next onset, at which a
  motion in the commanded direction is in progress (0 if one already is at the onset). An
  onset with the tendon already within ``END_TOLERANCE`` of the commanded end needs no
  motion and is counted apart (``no_motion_needed``); one that gets no such motion before
  the next onset is a *miss*. The latency includes the subject's own reaction to the cue.
- **Spurious motion**: a motion that starts against the true command in force at its start
  (the tail of a right motion running on past the next onset is not one); counted per
  minute of the task.
- **Handover**: a cycle in which the hand was open (tendon within ``end_tolerance`` of
  retracted) at the end of the reach, closed (within it of extended) at the end of the
  grasp and throughout the carry, and open again at the end of the release.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis.array_types import FloatArray
from orthosis.functional_task import FunctionalTask, TaskPhase
from orthosis.intents import MotorCommand, motor_commands
from orthosis.model.model_file import Method
from orthosis.studies.metrics import motor_command_accuracy

HOLD = -1
"""Code of a held motor in the per-tick command arrays (beside ``MotorCommand``'s 0 and 1)."""
MOTION_THRESHOLD_COUNTS = 10.0
"""10 counts in 10 ms: 1,000 counts/s, a fifth of the motor's top speed. A held motor's
encoder does not change; a commanded stroke moves it by tens of counts per tick at once."""
CONTINUE_COUNTS = 1.0
"""A motion goes on while the encoder keeps moving its way by at least a count per tick."""
END_TOLERANCE = 0.2
"""Within a fifth of the stroke of an end, the tendon counts as at that end."""
TICK_S = TICK_PERIOD_NS / 1e9


@dataclass(frozen=True)
class TendonRange:
    """The encoder's two ends, in counts."""

    extended_counts: float
    retracted_counts: float

    def __post_init__(self) -> None:
        if not self.retracted_counts > self.extended_counts:
            raise ValueError(
                f"retracted_counts {self.retracted_counts} must exceed "
                f"extended_counts {self.extended_counts}"
            )

    def fraction(self, encoder_counts: FloatArray) -> FloatArray:
        """How far retracted (n,): 0 at the extended end, 1 at the retracted end."""
        stroke = self.retracted_counts - self.extended_counts
        counts = np.asarray(encoder_counts, dtype=np.float64)
        fraction: FloatArray = (counts - self.extended_counts) / stroke
        return fraction


@dataclass(frozen=True, eq=False)
class TrialTrace:
    """One closed-loop run, tick by tick (n ticks from the task's start):

    ``true_intents`` (n,) int8 labels; ``intents`` (n,) int8 the classifier's intents;
    ``confidences`` (n, 3) its ensemble output; ``commands`` (n,) int8 the command sent to
    the motor after each tick's intent (``MotorCommand`` codes, ``HOLD`` when held);
    ``drives`` (n,) int8 what the firmware drove the motor with during each tick (same codes);
    ``encoder_counts``, ``joint_angle_rad``, ``pressure_n`` (n,) the sensors at each tick;
    ``emg`` (n, 8) the EMG features; ``button`` (n,) bool the emergency button;
    ``update_ticks`` the ticks after which the model changed (oracle update or re-alignment).
    """

    method: Method
    true_intents: NDArray[np.int8]
    intents: NDArray[np.int8]
    confidences: FloatArray
    commands: NDArray[np.int8]
    drives: NDArray[np.int8]
    encoder_counts: FloatArray
    joint_angle_rad: FloatArray
    pressure_n: FloatArray
    emg: FloatArray
    button: NDArray[np.bool_]
    update_ticks: tuple[int, ...]
    oracle_updates: int
    realignments: int

    @property
    def ticks(self) -> int:
        return int(self.true_intents.shape[0])

    @property
    def times_s(self) -> FloatArray:
        times: FloatArray = np.arange(self.ticks, dtype=np.float64) * TICK_S
        return times

    @property
    def true_commands(self) -> NDArray[np.int8]:
        return motor_commands(self.true_intents)

    def equals(self, other: TrialTrace) -> bool:
        """Every array and count equal (for determinism checks)."""
        return all(
            np.array_equal(getattr(self, name), getattr(other, name))
            for name in self.__dataclass_fields__
        )


@dataclass(frozen=True)
class Responses:
    """Per intent onset: ``onset_ticks`` all onsets; ``latencies_s`` of those answered
    (in order, with ``response_ticks``); ``misses`` and ``no_motion_needed`` the rest."""

    onset_ticks: tuple[int, ...]
    response_ticks: tuple[int, ...]
    latencies_s: tuple[float, ...]
    misses: int
    no_motion_needed: int


def command_onsets(true_commands: NDArray[np.integer]) -> NDArray[np.int64]:
    """Ticks where the true command changes (n,) → (k,); the stream starts at "extend"."""
    commands = np.asarray(true_commands)
    previous = np.concatenate([[int(MotorCommand.EXTEND_TENDON)], commands[:-1]])
    onsets: NDArray[np.int64] = np.flatnonzero(commands != previous).astype(np.int64)
    return onsets


@dataclass(frozen=True)
class TendonMotion:
    """One motion of the tendon: ticks ``start`` … ``end`` − 1, ``direction`` +1 toward
    retracted (the hand opening), −1 toward extended."""

    start: int
    end: int
    direction: int


def tendon_motions(
    encoder_counts: FloatArray,
    *,
    threshold_counts: float = MOTION_THRESHOLD_COUNTS,
    continue_counts: float = CONTINUE_COUNTS,
) -> list[TendonMotion]:
    """The motions in a stream of encoder readings (n,): each starts at a tick whose reading
    moved at least ``threshold_counts`` since the previous one and lasts while the readings
    keep moving that way by at least ``continue_counts`` — so a stroke's slow approach to its
    end stays one motion, however its speed hovers round the threshold."""
    steps = np.diff(np.asarray(encoder_counts, dtype=np.float64), prepend=encoder_counts[0])
    motions: list[TendonMotion] = []
    start, direction = -1, 0
    for tick, step in enumerate(steps.tolist()):
        if direction and step * direction >= continue_counts:
            continue
        if direction:
            motions.append(TendonMotion(start, tick, direction))
            direction = 0
        if abs(step) >= threshold_counts:
            start, direction = tick, 1 if step > 0 else -1
    if direction:
        motions.append(TendonMotion(start, steps.shape[0], direction))
    return motions


def motion_in_progress(motions: list[TendonMotion], n: int) -> NDArray[np.int8]:
    """Per tick (n,): the direction of the motion in progress, 0 while the tendon is still."""
    moving = np.zeros(n, dtype=np.int8)
    for motion in motions:
        moving[motion.start : motion.end] = motion.direction
    return moving


def _direction(command: int) -> int:
    return 1 if command == MotorCommand.RETRACT_TENDON else -1


def response_latencies(
    true_commands: NDArray[np.integer],
    encoder_counts: FloatArray,
    tendon: TendonRange,
    *,
    end_tolerance: float = END_TOLERANCE,
) -> Responses:
    """Latency from each intent onset to tendon motion in the commanded direction (0 when
    such a motion is already in progress at the onset)."""
    commands = np.asarray(true_commands)
    n = commands.shape[0]
    moving = motion_in_progress(tendon_motions(encoder_counts), n)
    fraction = tendon.fraction(encoder_counts)
    onsets = command_onsets(commands).tolist()
    ends = [*onsets[1:], n]
    responses: list[int] = []
    latencies: list[float] = []
    misses = no_motion = 0
    for onset, end in zip(onsets, ends, strict=True):
        direction = _direction(int(commands[onset]))
        if direction > 0:
            at_end = bool(fraction[onset] >= 1 - end_tolerance)
        else:
            at_end = bool(fraction[onset] <= end_tolerance)
        if at_end and moving[onset] != direction:
            no_motion += 1
            continue
        answered = np.flatnonzero(moving[onset:end] == direction)
        if answered.size == 0:
            misses += 1
            continue
        responses.append(onset + int(answered[0]))
        latencies.append(int(answered[0]) * TICK_S)
    return Responses(tuple(onsets), tuple(responses), tuple(latencies), misses, no_motion)


def spurious_motions(
    true_commands: NDArray[np.integer], encoder_counts: FloatArray
) -> list[TendonMotion]:
    """The motions that started against the true command in force at their start."""
    commands = np.asarray(true_commands)
    return [
        motion
        for motion in tendon_motions(encoder_counts)
        if motion.direction != _direction(int(commands[motion.start]))
    ]


def phase_ticks(task: FunctionalTask) -> list[tuple[TaskPhase, int, int, int]]:
    """(phase, cycle, first tick, end tick) of every step of ``task``."""
    return [
        (s.phase, s.cycle, s.step.start_ns // TICK_PERIOD_NS, s.step.end_ns // TICK_PERIOD_NS)
        for s in task.steps
    ]


def handovers(
    task: FunctionalTask,
    encoder_counts: FloatArray,
    tendon: TendonRange,
    *,
    end_tolerance: float = END_TOLERANCE,
) -> tuple[bool, ...]:
    """Per cycle of ``task``: whether its pick-and-handover succeeded (see the module)."""
    fraction = tendon.fraction(encoder_counts)
    n = fraction.shape[0]
    is_open, is_closed = fraction >= 1 - end_tolerance, fraction <= end_tolerance
    spans: dict[tuple[int, TaskPhase], tuple[int, int]] = {
        (cycle, phase): (first, min(end, n)) for phase, cycle, first, end in phase_ticks(task)
    }
    results = []
    for cycle in range(1, task.cycles + 1):
        reach, grasp, carry, release = (
            spans[(cycle, phase)]
            for phase in (TaskPhase.REACH, TaskPhase.GRASP, TaskPhase.CARRY, TaskPhase.RELEASE)
        )
        if min(reach[1], grasp[1], carry[1], release[1]) < 1 or release[1] <= release[0]:
            results.append(False)  # the run ended before this cycle did
            continue
        results.append(
            bool(
                is_open[reach[1] - 1]
                and is_closed[grasp[1] - 1]
                and np.all(is_closed[carry[0] : carry[1]])
                and is_open[release[1] - 1]
            )
        )
    return tuple(results)


@dataclass(frozen=True)
class TrialScore:
    """The scores of one closed-loop run (see the module for each definition)."""

    motor_command_accuracy: float
    response_latency_s_median: float  # NaN without any response
    response_latency_s_p90: float
    responses: int
    misses: int
    no_motion_needed: int
    spurious_motions: int
    spurious_motions_per_min: float
    handovers: int
    cycles: int
    oracle_updates: int
    realignments: int
    ticks: int

    @property
    def duration_s(self) -> float:
        return self.ticks * TICK_S


def score_trial(trace: TrialTrace, task: FunctionalTask, tendon: TendonRange) -> TrialScore:
    """Every score of ``trace``, a run of ``task`` on a tendon with ``tendon``'s ends."""
    truth = trace.true_commands
    responses = response_latencies(truth, trace.encoder_counts, tendon)
    spurious = spurious_motions(truth, trace.encoder_counts)
    latencies = np.asarray(responses.latencies_s)
    minutes = trace.ticks * TICK_S / 60
    done = handovers(task, trace.encoder_counts, tendon)
    return TrialScore(
        motor_command_accuracy=motor_command_accuracy(trace.commands, trace.true_intents),
        response_latency_s_median=float(np.median(latencies)) if latencies.size else math.nan,
        response_latency_s_p90=float(np.percentile(latencies, 90)) if latencies.size else math.nan,
        responses=len(responses.latencies_s),
        misses=responses.misses,
        no_motion_needed=responses.no_motion_needed,
        spurious_motions=len(spurious),
        spurious_motions_per_min=len(spurious) / minutes if minutes > 0 else math.nan,
        handovers=sum(done),
        cycles=len(done),
        oracle_updates=trace.oracle_updates,
        realignments=trace.realignments,
        ticks=trace.ticks,
    )
