"""The paper's online functional task (Sec. VIII, Fig. 4) as timed protocol steps: repeated
pick-and-handover cycles — reach for a block and open the hand, grasp it and close, carry it
with the arm off the table, release it into the experimenter's hand, return the arm and
relax — after a settling relax.

As in ``orthosis.protocols``, nothing here knows about a simulator or a device: a subject
performs the steps, and no step carries a motor command, because in the task the orthosis's
controller, not an experimenter, moves the tendon. Each step's ``condition`` carries the arm
pose only: reaching and grasping happen with the forearm on the table (the block lies
there), carrying and releasing with the arm lifted off it; the calibration (the abbreviated
protocol) saw only the arm off the table.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from types import MappingProxyType

import numpy as np

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis.intents import Intent
from orthosis.protocols import NS_PER_S, Condition, ProtocolStep, ScriptedSession


class TaskPhase(Enum):
    """The phases of the task; every cycle runs REACH … RETURN once."""

    SETTLE = "settle"
    REACH = "reach"
    GRASP = "grasp"
    CARRY = "carry"
    RELEASE = "release"
    RETURN = "return"


@dataclass(frozen=True)
class PhaseScript:
    """What the subject is asked to do in a phase, and where the arm is."""

    instruction: Intent
    arm_on_table: bool
    cue: str


PHASES: Mapping[TaskPhase, PhaseScript] = MappingProxyType(
    {
        TaskPhase.SETTLE: PhaseScript(
            Intent.RELAX, True, "Rest your forearm on the table and relax your hand"
        ),
        TaskPhase.REACH: PhaseScript(Intent.OPEN, True, "Reach for the block and open your hand"),
        TaskPhase.GRASP: PhaseScript(Intent.CLOSE, True, "Grasp the block: close your hand"),
        # Holding the block is a sustained grasp, so the intent stays "close".
        TaskPhase.CARRY: PhaseScript(
            Intent.CLOSE, False, "Lift the block and carry it to me; keep holding it"
        ),
        TaskPhase.RELEASE: PhaseScript(Intent.OPEN, False, "Open your hand and let go of it"),
        TaskPhase.RETURN: PhaseScript(
            Intent.RELAX, True, "Put your arm back on the table and relax your hand"
        ),
    }
)
CYCLE: tuple[TaskPhase, ...] = (
    TaskPhase.REACH,
    TaskPhase.GRASP,
    TaskPhase.CARRY,
    TaskPhase.RELEASE,
    TaskPhase.RETURN,
)


@dataclass(frozen=True)
class TaskTiming:
    """Ranges each phase's duration is drawn from, in seconds (uniform, rounded to 10 ms).

    A cycle lasts about 11 s (5.5 handovers a minute; the paper's two subjects managed
    seven). A phase in which the hand must move — reach, grasp, release — lasts at least
    ``motion_phase_min_s``: a stroke survivor reacts in up to about 0.7 s and a full tendon
    stroke takes about 1.2 s, so the hand can get there before the subject moves on.
    """

    settle_s: tuple[float, float] = (2.5, 3.5)
    reach_s: tuple[float, float] = (2.0, 3.0)
    grasp_s: tuple[float, float] = (2.0, 3.0)
    carry_s: tuple[float, float] = (1.5, 2.5)
    release_s: tuple[float, float] = (2.0, 3.0)
    return_s: tuple[float, float] = (1.0, 2.0)
    motion_phase_min_s: float = 1.9

    def __post_init__(self) -> None:
        for phase in TaskPhase:
            low, high = self.span(phase)
            if not 0.01 <= low <= high:
                raise ValueError(f"{phase.value}_s {(low, high)} must be 0.01 <= low <= high")
        for phase in (TaskPhase.REACH, TaskPhase.GRASP, TaskPhase.RELEASE):
            low = self.span(phase)[0]
            if low < self.motion_phase_min_s:
                raise ValueError(
                    f"{phase.value}_s starts at {low} s, shorter than the "
                    f"{self.motion_phase_min_s} s a reaction plus a tendon stroke take"
                )

    def span(self, phase: TaskPhase) -> tuple[float, float]:
        span: tuple[float, float] = getattr(self, f"{phase.value}_s")
        return span


@dataclass(frozen=True)
class TaskStep:
    """One step of the task: its phase, its cycle (0 for the settling relax, then 1, 2, …)
    and the protocol step the subject performs."""

    phase: TaskPhase
    cycle: int
    step: ProtocolStep


@dataclass(frozen=True)
class FunctionalTask:
    """The whole task: consecutive steps from time 0 (checked as a ``ScriptedSession``)."""

    steps: tuple[TaskStep, ...]

    def __post_init__(self) -> None:
        ScriptedSession("functional-task", tuple(s.step for s in self.steps))

    @property
    def session(self) -> ScriptedSession:
        return ScriptedSession("functional-task", tuple(s.step for s in self.steps))

    @property
    def cycles(self) -> int:
        return max(s.cycle for s in self.steps)

    @property
    def duration_ns(self) -> int:
        return self.steps[-1].step.end_ns

    @property
    def duration_s(self) -> float:
        return self.duration_ns / NS_PER_S

    @property
    def ticks(self) -> int:
        return self.duration_ns // TICK_PERIOD_NS


def _ns(seconds: float) -> int:
    return round(seconds * 100) * TICK_PERIOD_NS


def _draw(span: tuple[float, float], rng: np.random.Generator | None) -> int:
    low, high = span
    return _ns((low + high) / 2 if rng is None else float(rng.uniform(low, high)))


def task_step(phase: TaskPhase, cycle: int, start_ns: int, duration_ns: int) -> TaskStep:
    """The step of ``phase`` from ``start_ns`` for ``duration_ns``; its label is the
    instruction (the experimenter labels by the verbal command, as in the protocols)."""
    script = PHASES[phase]
    on_table, off_table = Condition.ARM_ON_TABLE_MOTOR_OFF, Condition.ARM_OFF_TABLE_MOTOR_ON
    condition = on_table if script.arm_on_table else off_table
    step = ProtocolStep(
        start_ns=start_ns,
        duration_ns=duration_ns,
        condition=condition,
        cue=script.cue,
        instruction=script.instruction,
        label=script.instruction,
    )
    return TaskStep(phase, cycle, step)


def pick_and_handover(
    cycles: int, rng: np.random.Generator | None = None, timing: TaskTiming | None = None
) -> FunctionalTask:
    """A settling relax, then ``cycles`` pick-and-handover cycles. Without ``rng`` every
    phase lasts the middle of its range."""
    if cycles < 1:
        raise ValueError(f"a functional task needs at least one cycle, got {cycles}")
    timing = timing if timing is not None else TaskTiming()
    steps = [task_step(TaskPhase.SETTLE, 0, 0, _draw(timing.settle_s, rng))]
    for cycle in range(1, cycles + 1):
        for phase in CYCLE:
            start = steps[-1].step.end_ns
            steps.append(task_step(phase, cycle, start, _draw(timing.span(phase), rng)))
    return FunctionalTask(tuple(steps))
