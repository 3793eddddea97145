"""The protocols as scripted sessions: Table I's labels, the walk round the table, the three
conditions of the complete protocol in order, the motor timing, validation, and that the
module stays independent of the simulator."""

from __future__ import annotations

import ast
import dataclasses
import itertools
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from orthosis.intents import Intent, MotorCommand
from orthosis.protocols import (
    NS_PER_S,
    TABLE_I,
    Condition,
    ProtocolStep,
    ProtocolTiming,
    ScriptedSession,
    TendonState,
    abbreviated_protocol,
    complete_protocol,
    free_steps,
    table_i_label,
)

MS = 1_000_000
SEEDS = range(6)
EXTENDED, RETRACTING, RETRACTED = TendonState
RELAX, OPEN, CLOSE = Intent


def protocols(seed: int) -> list[ScriptedSession]:
    rng = np.random.default_rng(seed)
    return [abbreviated_protocol(rng), complete_protocol(rng), complete_protocol()]


def test_table_i_has_the_papers_cells_and_a_blank_for_moving_relax() -> None:
    assert len(TABLE_I) == 8
    for (tendon, instruction), label in TABLE_I.items():
        assert label == instruction, tendon  # every label is the instruction
    with pytest.raises(ValueError, match="no label"):
        table_i_label(RETRACTING, RELAX)


@pytest.mark.parametrize("seed", SEEDS)
def test_every_label_is_table_i_of_the_tendon_at_the_cue_and_while_it_moves(seed: int) -> None:
    for protocol in protocols(seed):
        states = protocol.tendon_states_at_cue()
        assert states[0] == EXTENDED  # the protocol starts with the tendon extended
        for step, tendon in zip(protocol.steps, states, strict=True):
            assert step.label == TABLE_I[(tendon, step.instruction)]
            if step.motor_command is not None:
                assert step.label == TABLE_I[(RETRACTING, step.instruction)]


def visited_cells(
    protocol: ScriptedSession, condition: Condition
) -> list[tuple[TendonState, Intent]]:
    """The Table I cells a condition passes through, repeats merged."""
    cells: list[tuple[TendonState, Intent]] = []
    for step, tendon in zip(protocol.steps, protocol.tendon_states_at_cue(), strict=True):
        if step.condition != condition:
            continue
        cells.append((tendon, step.instruction))
        if step.motor_command is not None:
            after = RETRACTED if step.motor_command == MotorCommand.RETRACT_TENDON else EXTENDED
            cells += [(RETRACTING, step.instruction), (after, step.instruction)]
    return [cell for cell, _ in itertools.groupby(cells)]


@pytest.mark.parametrize("seed", SEEDS)
def test_with_the_motor_on_the_protocol_walks_table_i_counter_clockwise(seed: int) -> None:
    """From (extended, relax): left along the top, down the open column, right along the
    bottom, up the close column, back to the start — three or four times."""
    loop = [
        (EXTENDED, OPEN), (RETRACTING, OPEN), (RETRACTED, OPEN), (RETRACTED, RELAX),
        (RETRACTED, CLOSE), (RETRACTING, CLOSE), (EXTENDED, CLOSE), (EXTENDED, RELAX),
    ]  # fmt: skip
    for protocol in protocols(seed):
        cells = visited_cells(protocol, Condition.ARM_OFF_TABLE_MOTOR_ON)
        cycles = (len(cells) - 1) // len(loop)
        assert cycles in (3, 4)
        assert cells == [(EXTENDED, RELAX)] + loop * cycles


@pytest.mark.parametrize("seed", SEEDS)
def test_the_complete_protocol_has_the_three_conditions_in_order(seed: int) -> None:
    protocol = complete_protocol(np.random.default_rng(seed))
    spans = protocol.condition_spans()
    assert [condition for condition, _, _ in spans] == [
        Condition.ARM_ON_TABLE_MOTOR_OFF,
        Condition.ARM_OFF_TABLE_MOTOR_OFF,
        Condition.ARM_OFF_TABLE_MOTOR_ON,
    ]
    assert spans[0][1] == 0
    assert [end for _, _, end in spans[:-1]] == [start for _, start, _ in spans[1:]]
    assert spans[-1][2] == protocol.duration_ns
    for condition, _, _ in spans:
        steps = [s for s in protocol.steps if s.condition == condition]
        opens = sum(s.instruction == OPEN for s in steps)
        assert opens in (3, 4)  # "open and close their hand three to four times"
        assert sum(s.instruction == CLOSE for s in steps) == opens
        assert steps[0].instruction == RELAX
        assert steps[0].cue.startswith(("Rest your forearm", "Lift your arm", "Keep your arm"))
    assert 135 <= protocol.duration_s <= 185


def test_the_abbreviated_protocol_is_condition_three_only() -> None:
    protocol = abbreviated_protocol(np.random.default_rng(1))
    assert {step.condition for step in protocol.steps} == {Condition.ARM_OFF_TABLE_MOTOR_ON}
    assert protocol.name == "abbreviated"
    assert 40 <= protocol.duration_s <= 62


@pytest.mark.parametrize("seed", SEEDS)
def test_the_motor_moves_about_a_second_after_the_cue_and_only_with_the_motor_on(
    seed: int,
) -> None:
    timing = ProtocolTiming()
    for protocol in protocols(seed):
        for step in protocol.steps:
            if not step.condition.motor_on or step.instruction == RELAX:
                assert step.motor_command is None
                continue
            expected = (
                MotorCommand.RETRACT_TENDON
                if step.instruction == OPEN
                else MotorCommand.EXTEND_TENDON
            )
            assert step.motor_command == expected
            assert step.motor_delay_ns is not None
            assert 800 * MS <= step.motor_delay_ns <= 1_200 * MS
            # The tendon has stopped before the next cue: no (moving, relax) cell.
            travel_end = step.motor_delay_ns + timing.tendon_travel_s * NS_PER_S
            assert travel_end < step.duration_ns
        events = protocol.motor_events()
        assert [command for _, command in events] == [
            s.motor_command for s in protocol.steps if s.motor_command is not None
        ]
        assert all(a[0] < b[0] for a, b in itertools.pairwise(events))


def test_labels_and_conditions_at_times_follow_the_steps() -> None:
    protocol = complete_protocol(np.random.default_rng(3))
    times = np.arange(0, protocol.duration_ns + 500 * MS, 10 * MS, dtype=np.int64)
    labels, conditions = protocol.labels_at(times), protocol.conditions_at(times)
    for step in protocol.steps:
        inside = (times >= step.start_ns) & (times < step.end_ns)
        assert np.all(labels[inside] == step.label)
        assert np.all(conditions[inside] == step.condition)
    after = times >= protocol.duration_ns
    assert np.all(labels[after] == protocol.steps[-1].label)  # the last step holds on


def test_without_a_generator_the_script_is_fixed_for_a_live_calibration() -> None:
    protocol = abbreviated_protocol()
    assert protocol == abbreviated_protocol()
    durations = [step.duration_ns // MS for step in protocol.steps]
    assert durations == [3_000] + [4_000, 3_000, 4_000, 3_000] * 3  # middles, three cycles
    assert {step.motor_delay_ns for step in protocol.steps if step.motor_delay_ns} == {1_000 * MS}


def test_every_step_lies_on_the_10_ms_grid() -> None:
    for seed in SEEDS:
        for protocol in protocols(seed):
            for step in protocol.steps:
                assert step.start_ns % (10 * MS) == 0
                assert step.duration_ns % (10 * MS) == 0


def step(start_ms: int, duration_ms: int, **changes: Any) -> ProtocolStep:
    """An open step in condition three without a motor command, with ``changes``."""
    base = ProtocolStep(
        start_ns=start_ms * MS,
        duration_ns=duration_ms * MS,
        condition=Condition.ARM_OFF_TABLE_MOTOR_ON,
        cue="Open your hand",
        instruction=OPEN,
        label=OPEN,
    )
    return dataclasses.replace(base, **changes)


@pytest.mark.parametrize(
    ("steps", "message"),
    [
        ((), "no steps"),
        ((step(0, 1_000), step(1_010, 1_000)), "starts at"),
        ((step(0, 1_005),), "duration"),
        ((step(0, 1_000, motor_command=MotorCommand.RETRACT_TENDON),), "needs a delay"),
        (
            (step(0, 4_000, condition=Condition.ARM_OFF_TABLE_MOTOR_OFF,
                  motor_command=MotorCommand.RETRACT_TENDON, motor_delay_ns=1_000 * MS),),
            "motor command in condition",
        ),
        (
            (step(0, 4_000, instruction=RELAX, label=RELAX,
                  motor_command=MotorCommand.RETRACT_TENDON, motor_delay_ns=1_000 * MS),),
            "relax moves no motor",
        ),
        (
            (step(0, 1_000, motor_command=MotorCommand.RETRACT_TENDON,
                  motor_delay_ns=1_000 * MS),),
            "outside the step",
        ),
    ],
)  # fmt: skip
def test_malformed_scripts_are_refused(steps: tuple[ProtocolStep, ...], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ScriptedSession("bad", steps)


def test_a_timing_whose_holds_end_while_the_tendon_moves_is_refused() -> None:
    with pytest.raises(ValueError, match="travelled"):
        ProtocolTiming(hold_s=(2.0, 3.0))
    with pytest.raises(ValueError, match="cycles"):
        ProtocolTiming(cycles=(4, 3))


def test_free_practice_never_repeats_an_instruction_and_moves_the_motor() -> None:
    steps = list(itertools.islice(free_steps(np.random.default_rng(2)), 200))
    assert steps[0].instruction == RELAX
    assert all(a.instruction != b.instruction for a, b in itertools.pairwise(steps))
    assert all(a.end_ns == b.start_ns for a, b in itertools.pairwise(steps))
    assert all(2_000 * MS <= s.duration_ns <= 5_000 * MS for s in steps)
    assert all((s.motor_command is None) == (s.instruction == RELAX) for s in steps)
    assert {s.condition for s in steps} == {Condition.ARM_OFF_TABLE_MOTOR_ON}


def test_the_protocols_module_knows_nothing_of_the_simulator() -> None:
    source = Path(__file__).resolve().parents[2] / "shared" / "orthosis" / "protocols.py"
    imported: set[str] = set()
    for node in ast.walk(ast.parse(source.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module)
        elif isinstance(node, ast.Import):
            imported.update(alias.name for alias in node.names)
    simulator = {"simulation", "simulated_subject", "simulated_session", "drift_effects"}
    assert imported  # the walk found the imports
    assert not {name.removeprefix("orthosis.") for name in imported} & simulator
