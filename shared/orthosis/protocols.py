"""The paper's data-collection protocols (Sec. VI-A, Table I) as scripted sessions: timed
steps, each with the cue for the subject, the instruction, the ground-truth label, the motor
command and the condition.

Nothing here knows about a simulator: the simulated subject performs these scripts, and a
live calibration shows the same cues and sends the same motor commands to the device.

- **Complete protocol**: three conditions in order — arm on table motor off; arm off table
  motor off; arm off table motor on — each a settling relax, then three or four times open,
  relax, close, relax.
- **Abbreviated protocol**: the third condition only.
- **Labels** follow the instruction in every cell of Table I; with the motor on, the
  experimenter moves the motor about one second after the verbal command (open → retract
  the tendon, close → release it), and a relax cue only comes once the tendon has stopped,
  so the table's blank cell (tendon moving, relax) never occurs.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from enum import Enum, IntEnum
from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis.intents import Intent, MotorCommand

NS_PER_S = 1_000_000_000


class Condition(IntEnum):
    """The three conditions of the complete protocol, numbered as in the paper."""

    ARM_ON_TABLE_MOTOR_OFF = 1
    ARM_OFF_TABLE_MOTOR_OFF = 2
    ARM_OFF_TABLE_MOTOR_ON = 3

    @property
    def arm_on_table(self) -> bool:
        return self == Condition.ARM_ON_TABLE_MOTOR_OFF

    @property
    def motor_on(self) -> bool:
        return self == Condition.ARM_OFF_TABLE_MOTOR_ON

    @property
    def title(self) -> str:
        """The paper's name of the condition, e.g. "arm on table, motor off"."""
        arm = "arm on table" if self.arm_on_table else "arm off table"
        return f"{arm}, motor {'on' if self.motor_on else 'off'}"


class TendonState(Enum):
    """The rows of Table I. ``RETRACTING`` is the tendon in motion: the paper's row covers
    both the retraction after "open" and the release after "close"."""

    EXTENDED = "extended"
    RETRACTING = "retracting"
    RETRACTED = "retracted"


# Table I: (device state, instruction) → label. The blank cell (retracting, relax) is absent.
TABLE_I: Mapping[tuple[TendonState, Intent], Intent] = MappingProxyType(
    {
        (TendonState.EXTENDED, Intent.OPEN): Intent.OPEN,
        (TendonState.EXTENDED, Intent.RELAX): Intent.RELAX,
        (TendonState.EXTENDED, Intent.CLOSE): Intent.CLOSE,
        (TendonState.RETRACTING, Intent.OPEN): Intent.OPEN,
        (TendonState.RETRACTING, Intent.CLOSE): Intent.CLOSE,
        (TendonState.RETRACTED, Intent.OPEN): Intent.OPEN,
        (TendonState.RETRACTED, Intent.RELAX): Intent.RELAX,
        (TendonState.RETRACTED, Intent.CLOSE): Intent.CLOSE,
    }
)

CUES: Mapping[Intent, str] = MappingProxyType(
    {
        Intent.RELAX: "Relax your hand",
        Intent.OPEN: "Open your hand",
        Intent.CLOSE: "Close your hand",
    }
)
CONDITION_CUES: Mapping[Condition, str] = MappingProxyType(
    {
        Condition.ARM_ON_TABLE_MOTOR_OFF: "Rest your forearm on the table and relax your hand",
        Condition.ARM_OFF_TABLE_MOTOR_OFF: "Lift your arm off the table, hold it there "
        "and relax your hand",
        Condition.ARM_OFF_TABLE_MOTOR_ON: "Keep your arm off the table; the motor is on now. "
        "Relax your hand",
    }
)


def table_i_label(tendon: TendonState, instruction: Intent) -> Intent:
    """The label Table I assigns; ``ValueError`` for its blank cell (tendon moving, relax)."""
    label = TABLE_I.get((tendon, instruction))
    if label is None:
        raise ValueError(f"Table I has no label for tendon {tendon.value} and {instruction.name}")
    return label


@dataclass(frozen=True)
class ProtocolStep:
    """One verbal instruction, held from ``start_ns`` for ``duration_ns`` (sensor time from
    the session start, multiples of 10 ms). With the motor on, ``motor_command`` is sent
    ``motor_delay_ns`` after the cue; both are None when the step moves nothing."""

    start_ns: int
    duration_ns: int
    condition: Condition
    cue: str
    instruction: Intent
    label: Intent
    motor_command: MotorCommand | None = None
    motor_delay_ns: int | None = None

    @property
    def end_ns(self) -> int:
        return self.start_ns + self.duration_ns

    @property
    def motor_time_ns(self) -> int | None:
        """When the motor command is sent, or None."""
        return None if self.motor_delay_ns is None else self.start_ns + self.motor_delay_ns


@dataclass(frozen=True)
class ScriptedSession:
    """A finite script: consecutive steps from time 0. Checked on construction."""

    name: str
    steps: tuple[ProtocolStep, ...]

    def __post_init__(self) -> None:
        if not self.steps:
            raise ValueError(f"protocol {self.name!r} has no steps")
        expected_start = 0
        for index, step in enumerate(self.steps):
            where = f"protocol {self.name!r} step {index}"
            if step.start_ns != expected_start:
                raise ValueError(f"{where} starts at {step.start_ns} ns, not {expected_start}")
            if step.duration_ns <= 0 or step.duration_ns % TICK_PERIOD_NS:
                raise ValueError(f"{where}: duration {step.duration_ns} ns is not k·10 ms > 0")
            _check_motor(step, where)
            expected_start = step.end_ns

    @property
    def duration_ns(self) -> int:
        return self.steps[-1].end_ns

    @property
    def duration_s(self) -> float:
        return self.duration_ns / NS_PER_S

    def condition_spans(self) -> tuple[tuple[Condition, int, int], ...]:
        """(condition, start ns, end ns) of each run of steps in one condition, in order."""
        spans: list[tuple[Condition, int, int]] = []
        for step in self.steps:
            if spans and spans[-1][0] == step.condition:
                spans[-1] = (step.condition, spans[-1][1], step.end_ns)
            else:
                spans.append((step.condition, step.start_ns, step.end_ns))
        return tuple(spans)

    def step_indices_at(self, times_ns: NDArray[np.int64]) -> NDArray[np.int64]:
        """Index of the step in force at each time (n,); the last step holds on after the end."""
        starts = np.array([step.start_ns for step in self.steps], dtype=np.int64)
        indices: NDArray[np.int64] = np.maximum(
            np.searchsorted(starts, times_ns, side="right") - 1, 0
        )
        return indices

    def labels_at(self, times_ns: NDArray[np.int64]) -> NDArray[np.int8]:
        """Ground-truth label (``Intent`` code) at each time, (n,) int8."""
        labels = np.array([int(step.label) for step in self.steps], dtype=np.int8)
        return labels[self.step_indices_at(times_ns)]

    def conditions_at(self, times_ns: NDArray[np.int64]) -> NDArray[np.int8]:
        """``Condition`` code at each time, (n,) int8."""
        codes = np.array([int(step.condition) for step in self.steps], dtype=np.int8)
        return codes[self.step_indices_at(times_ns)]

    def motor_events(self) -> tuple[tuple[int, MotorCommand], ...]:
        """(time ns, command) of every motor command the experimenter sends, in order."""
        return tuple(
            (step.start_ns + step.motor_delay_ns, step.motor_command)
            for step in self.steps
            if step.motor_command is not None and step.motor_delay_ns is not None
        )

    def tendon_states_at_cue(self) -> tuple[TendonState, ...]:
        """The tendon at each cue: extended at the start, then as the last command left it
        (a relax cue comes only after the tendon has stopped)."""
        states: list[TendonState] = []
        tendon = TendonState.EXTENDED
        for step in self.steps:
            states.append(tendon)
            if step.motor_command is not None:
                retract = step.motor_command == MotorCommand.RETRACT_TENDON
                tendon = TendonState.RETRACTED if retract else TendonState.EXTENDED
        return tuple(states)


def _check_motor(step: ProtocolStep, where: str) -> None:
    if (step.motor_command is None) != (step.motor_delay_ns is None):
        raise ValueError(f"{where}: a motor command needs a delay and a delay a command")
    if step.motor_command is None or step.motor_delay_ns is None:
        return
    if not step.condition.motor_on:
        raise ValueError(f"{where}: motor command in condition {step.condition.title!r}")
    if step.instruction == Intent.RELAX:
        raise ValueError(f"{where}: relax moves no motor (Table I's blank cell)")
    if not 0 <= step.motor_delay_ns < step.duration_ns or step.motor_delay_ns % TICK_PERIOD_NS:
        raise ValueError(f"{where}: motor delay {step.motor_delay_ns} ns outside the step")


@dataclass(frozen=True)
class ProtocolTiming:
    """Ranges the experimenter's timing is drawn from, in seconds (uniform, rounded to 10 ms).

    Holds of 3.5–4.5 s and relaxes of 2.5–3.5 s make a cycle of about 14 s, so three to
    four cycles per condition give 45–60 s, the length of the lab's short calibration
    recordings; the motor is commanded 0.8–1.2 s after the cue ("approximately one second",
    paper Sec. VI-A). ``tendon_travel_s`` bounds how long the orthosis takes for a full
    stroke: a hold must last longer than the motor delay plus that, so the next cue never
    falls while the tendon moves.
    """

    settle_s: tuple[float, float] = (2.5, 3.5)
    hold_s: tuple[float, float] = (3.5, 4.5)
    relax_s: tuple[float, float] = (2.5, 3.5)
    cycles: tuple[int, int] = (3, 4)
    motor_delay_s: tuple[float, float] = (0.8, 1.2)
    tendon_travel_s: float = 1.5

    def __post_init__(self) -> None:
        if self.hold_s[0] <= self.motor_delay_s[1] + self.tendon_travel_s:
            raise ValueError(
                f"holds of {self.hold_s[0]} s end before a motor commanded after "
                f"{self.motor_delay_s[1]} s has travelled for {self.tendon_travel_s} s"
            )
        if not 1 <= self.cycles[0] <= self.cycles[1]:
            raise ValueError(f"cycles {self.cycles} must be an increasing pair >= 1")


def _ns(seconds: float) -> int:
    return round(seconds * 100) * TICK_PERIOD_NS  # on the 10 ms grid


def _draw(span: tuple[float, float], rng: np.random.Generator | None) -> int:
    """A duration in ns: the middle of ``span`` without ``rng`` (a fixed live script)."""
    low, high = span
    return _ns((low + high) / 2 if rng is None else float(rng.uniform(low, high)))


def _step(
    start: int,
    duration: int,
    condition: Condition,
    instruction: Intent,
    tendon: TendonState,
    *,
    cue: str | None = None,
    motor_delay: int | None = None,
) -> ProtocolStep:
    command: MotorCommand | None = None
    if motor_delay is not None:
        open_hand = instruction == Intent.OPEN
        command = MotorCommand.RETRACT_TENDON if open_hand else MotorCommand.EXTEND_TENDON
    return ProtocolStep(
        start_ns=start,
        duration_ns=duration,
        condition=condition,
        cue=CUES[instruction] if cue is None else cue,
        instruction=instruction,
        label=table_i_label(tendon, instruction),
        motor_command=command,
        motor_delay_ns=motor_delay,
    )


def condition_steps(
    condition: Condition,
    start_ns: int,
    rng: np.random.Generator | None = None,
    timing: ProtocolTiming | None = None,
) -> list[ProtocolStep]:
    """One condition from ``start_ns``: a settling relax with the condition's cue, then three
    or four cycles of open, relax, close, relax (counter-clockwise round Table I). The
    tendon is extended at its start and end. Without ``rng``: the shortest cycle count and
    the middle of every range."""
    timing = timing if timing is not None else ProtocolTiming()
    motor = condition.motor_on
    steps = [
        _step(
            start_ns,
            _draw(timing.settle_s, rng),
            condition,
            Intent.RELAX,
            TendonState.EXTENDED,
            cue=CONDITION_CUES[condition],
        )
    ]
    low, high = timing.cycles
    cycles = low if rng is None else int(rng.integers(low, high + 1))
    extended, retracted = TendonState.EXTENDED, TendonState.RETRACTED
    after_open = retracted if motor else extended
    pattern = (
        (Intent.OPEN, timing.hold_s, extended),
        (Intent.RELAX, timing.relax_s, after_open),
        (Intent.CLOSE, timing.hold_s, after_open),
        (Intent.RELAX, timing.relax_s, extended),
    )
    for _ in range(cycles):
        for instruction, span, tendon in pattern:
            delay = None
            if motor and instruction != Intent.RELAX:
                delay = _draw(timing.motor_delay_s, rng)
            steps.append(
                _step(
                    steps[-1].end_ns,
                    _draw(span, rng),
                    condition,
                    instruction,
                    tendon,
                    motor_delay=delay,
                )
            )
    return steps


def abbreviated_protocol(
    rng: np.random.Generator | None = None, timing: ProtocolTiming | None = None
) -> ScriptedSession:
    """The abbreviated protocol: condition three (arm off table, motor on) only."""
    steps = condition_steps(Condition.ARM_OFF_TABLE_MOTOR_ON, 0, rng, timing)
    return ScriptedSession("abbreviated", tuple(steps))


def complete_protocol(
    rng: np.random.Generator | None = None, timing: ProtocolTiming | None = None
) -> ScriptedSession:
    """The complete protocol: conditions one, two and three, in that order."""
    steps: list[ProtocolStep] = []
    for condition in Condition:
        steps += condition_steps(condition, steps[-1].end_ns if steps else 0, rng, timing)
    return ScriptedSession("complete", tuple(steps))


FREE_HOLD_S = (2.0, 5.0)


def free_steps(
    rng: np.random.Generator, timing: ProtocolTiming | None = None
) -> Iterator[ProtocolStep]:
    """Endless free practice in condition three for demos: holds of 2–5 s, never the same
    instruction twice, starting relaxed; open and close move the motor as in the protocol.

    Not a Table I script: a short hold can end while the tendon still moves, and close may
    follow open directly. Each label is still the instruction.
    """
    timing = timing if timing is not None else ProtocolTiming()
    condition = Condition.ARM_OFF_TABLE_MOTOR_ON
    start, instruction = 0, Intent.RELAX
    while True:
        duration = _draw(FREE_HOLD_S, rng)
        delay = None
        if instruction != Intent.RELAX:
            delay = min(_draw(timing.motor_delay_s, rng), duration - TICK_PERIOD_NS)
        command = None
        if delay is not None:
            opening = instruction == Intent.OPEN
            command = MotorCommand.RETRACT_TENDON if opening else MotorCommand.EXTEND_TENDON
        yield ProtocolStep(
            start, duration, condition, CUES[instruction], instruction, instruction, command, delay
        )
        start += duration
        others = [other for other in Intent if other != instruction]
        instruction = others[int(rng.integers(len(others)))]
