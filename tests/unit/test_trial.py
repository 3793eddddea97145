"""The functional task in closed loop (``orthosis trial``): the task's steps, the scores on
hand-built traces, that the loop really closes (the tendon goes where the firmware drives
it), that a run is deterministic for a seed and independent of how many processes ran it,
and the command's files."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image

from orthosis.algorithm.algorithm_config import Thresholds
from orthosis.functional_task import (
    CYCLE,
    PHASES,
    TaskPhase,
    TaskTiming,
    pick_and_handover,
)
from orthosis.intents import Intent, motor_commands
from orthosis.protocols import Condition
from orthosis.studies.trial_metrics import (
    HOLD,
    TendonRange,
    command_onsets,
    handovers,
    phase_ticks,
    response_latencies,
    spurious_motions,
    tendon_motions,
)
from orthosis_services.cli import trial_command
from orthosis_services.cli.closed_loop_trial import TrialConfig, run_method, tendon_range

RELAX, OPEN, CLOSE = Intent
TENDON = TendonRange(0.0, 5_000.0)
ONE_CYCLE = TrialConfig(cycles=1, methods=("se-partial",))


def run_cli(*arguments: str) -> int:
    parser = argparse.ArgumentParser(prog="orthosis trial")
    trial_command.add_arguments(parser)
    return trial_command.run(parser.parse_args(list(arguments)))


# --- the task ---------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_task_is_a_settle_then_cycles_of_the_five_phases_in_order(seed: int) -> None:
    timing = TaskTiming()
    task = pick_and_handover(4, np.random.default_rng(seed), timing)
    assert [s.phase for s in task.steps] == [TaskPhase.SETTLE, *CYCLE * 4]
    assert [s.cycle for s in task.steps] == [0] + [c for c in (1, 2, 3, 4) for _ in CYCLE]
    assert task.cycles == 4
    start = 0
    for item in task.steps:
        step, script = item.step, PHASES[item.phase]
        assert step.start_ns == start
        start = step.end_ns
        assert step.instruction == step.label == script.instruction
        assert step.condition.arm_on_table == script.arm_on_table
        assert step.motor_command is None  # the device, not an experimenter, moves the motor
        low, high = timing.span(item.phase)
        assert low - 0.005 <= step.duration_ns / 1e9 <= high + 0.005
    assert task.duration_ns == start
    assert task.ticks * 10_000_000 == start


def test_carrying_and_releasing_happen_off_the_table_reaching_and_grasping_on_it() -> None:
    task = pick_and_handover(1)
    conditions = {s.phase: s.step.condition for s in task.steps}
    assert conditions[TaskPhase.CARRY] == conditions[TaskPhase.RELEASE]
    assert conditions[TaskPhase.CARRY] == Condition.ARM_OFF_TABLE_MOTOR_ON
    for phase in (TaskPhase.SETTLE, TaskPhase.REACH, TaskPhase.GRASP, TaskPhase.RETURN):
        assert conditions[phase].arm_on_table
    assert [PHASES[p].instruction for p in CYCLE] == [OPEN, CLOSE, CLOSE, OPEN, RELAX]


def test_the_task_is_seeded_and_the_middle_of_every_range_without_a_generator() -> None:
    def durations(task_seed: int) -> list[int]:
        task = pick_and_handover(3, np.random.default_rng(task_seed))
        return [s.step.duration_ns for s in task.steps]

    assert durations(5) == durations(5)
    assert durations(5) != durations(6)
    fixed = pick_and_handover(2)
    timing = TaskTiming()
    for item in fixed.steps:
        assert item.step.duration_ns / 1e9 == pytest.approx(sum(timing.span(item.phase)) / 2)


def test_bad_task_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="at least one cycle"):
        pick_and_handover(0)
    with pytest.raises(ValueError, match="reaction plus a tendon stroke"):
        TaskTiming(grasp_s=(1.0, 3.0))
    with pytest.raises(ValueError, match="carry_s"):
        TaskTiming(carry_s=(2.0, 1.0))


# --- the scores, on traces built by hand ------------------------------------------------


def labels(*runs: tuple[Intent, int]) -> np.ndarray:
    return np.concatenate([np.full(n, int(intent), dtype=np.int8) for intent, n in runs])


def ramp(values: list[float], start: int, step: float, ticks: int) -> None:
    """Move ``values`` by ``step`` per tick for ``ticks`` ticks from ``start``, then hold."""
    for tick in range(start, len(values)):
        moved = min(tick - start + 1, ticks)
        values[tick] = values[start - 1] + step * moved


def test_latency_is_the_time_from_each_onset_to_motion_in_the_commanded_direction() -> None:
    truth = motor_commands(labels((RELAX, 10), (OPEN, 140), (CLOSE, 150), (RELAX, 100)))
    encoder = [0.0] * 400
    ramp(encoder, 40, 100.0, 50)  # opens from tick 40: 0.30 s after the onset at 10
    ramp(encoder, 190, -100.0, 50)  # closes from tick 190: 0.40 s after the onset at 150
    assert command_onsets(truth).tolist() == [10, 150]
    responses = response_latencies(truth, np.array(encoder), TENDON)
    assert responses.onset_ticks == (10, 150)
    assert responses.response_ticks == (40, 190)
    assert responses.latencies_s == pytest.approx((0.30, 0.40))
    assert (responses.misses, responses.no_motion_needed) == (0, 0)
    assert spurious_motions(truth, np.array(encoder)) == []


def test_an_onset_without_motion_is_a_miss_and_one_already_at_its_end_needs_none() -> None:
    truth = motor_commands(labels((OPEN, 100), (CLOSE, 100), (OPEN, 100)))
    encoder = np.full(300, 4_900.0)  # retracted from the start, never moves
    responses = response_latencies(truth, encoder, TENDON)
    # Open at 0: already retracted. Close at 100: never moves. Open at 200: retracted.
    assert responses.onset_ticks == (0, 100, 200)
    assert responses.latencies_s == ()
    assert responses.misses == 1
    assert responses.no_motion_needed == 2


def test_a_motion_already_under_way_at_the_onset_answers_it_at_once() -> None:
    truth = motor_commands(labels((RELAX, 50), (OPEN, 150)))
    encoder = [0.0] * 200
    ramp(encoder, 45, 60.0, 80)  # the tendon started opening before the label
    responses = response_latencies(truth, np.array(encoder), TENDON)
    assert responses.latencies_s == (0.0,)
    motions = spurious_motions(truth, np.array(encoder))
    assert [m.start for m in motions] == [45]  # it started while the intent was closed


def test_spurious_motions_are_motions_that_start_against_the_intent() -> None:
    truth = motor_commands(labels((RELAX, 10), (OPEN, 140), (CLOSE, 250)))
    encoder = [0.0] * 400
    ramp(encoder, 40, 100.0, 50)  # right: opens
    ramp(encoder, 120, -50.0, 5)  # wrong: closes a little while the intent is open
    ramp(encoder, 125, 50.0, 5)  # right: opens again
    ramp(encoder, 190, -100.0, 50)  # right: closes
    ramp(encoder, 350, 20.0, 5)  # wrong: opens while the intent is close
    motions = spurious_motions(truth, np.array(encoder))
    assert [(m.start, m.end, m.direction) for m in motions] == [(120, 125, -1), (350, 355, 1)]


def test_a_strokes_slow_tail_stays_one_motion_and_is_not_spurious_after_the_next_onset() -> None:
    truth = motor_commands(labels((OPEN, 100), (CLOSE, 100)))
    encoder = [0.0] * 200
    ramp(encoder, 10, 50.0, 80)  # 4,000 counts fast
    # then a slow approach across the close onset at tick 100, below the start threshold
    for tick, step in zip(range(90, 130), [12, 9, 11, 8, *[3] * 36], strict=True):
        encoder[tick] = encoder[tick - 1] + step
    for tick in range(130, 200):
        encoder[tick] = encoder[129]
    motions = tendon_motions(np.array(encoder))
    assert [(m.start, m.end, m.direction) for m in motions] == [(10, 130, 1)]
    assert spurious_motions(truth, np.array(encoder)) == []
    assert response_latencies(truth, np.array(encoder), TENDON).misses == 1  # never closed


def test_a_handover_needs_the_hand_open_closed_through_the_carry_and_open_again() -> None:
    task = pick_and_handover(3)
    spans = {(phase, cycle): (first, end) for phase, cycle, first, end in phase_ticks(task)}
    encoder = np.zeros(task.ticks)  # extended (closed) unless opened below
    for cycle in (1, 2, 3):
        for phase in (TaskPhase.REACH, TaskPhase.RELEASE):
            first, end = spans[(phase, cycle)]
            encoder[first + 50 : end] = 5_000.0  # opened half a second into the phase
    first, _ = spans[(TaskPhase.CARRY, 2)]
    encoder[first : first + 20] = 5_000.0  # the hand opened while carrying: dropped
    _, end = spans[(TaskPhase.RELEASE, 3)]
    encoder[end - 1] = 2_500.0  # half open when the block is handed over
    assert handovers(task, encoder, TENDON) == (True, False, False)


# --- the closed loop --------------------------------------------------------------------


def test_the_tendon_goes_where_the_firmware_drives_it_not_where_the_script_says() -> None:
    """Thresholds no probability can pass keep the classifier at relax, so the bridge keeps
    "extend" although the task asks to open; the emergency button then retracts the tendon
    and its release extends it again."""
    config = ONE_CYCLE.model_copy(update={"thresholds": Thresholds(relax=1.0, open=1.0, close=1.0)})
    task = config.task()
    spans = {phase: (first, end) for phase, _, first, end in phase_ticks(task)}
    press = (spans[TaskPhase.GRASP][0] * 0.01, spans[TaskPhase.GRASP][0] * 0.01 + 2.0)
    run = run_method(config.model_copy(update={"button_presses": (press,)}), "se-partial")
    trace, tendon = run.trace, tendon_range(config.subject())
    fraction = tendon.fraction(trace.encoder_counts)
    reach = slice(*spans[TaskPhase.REACH])
    assert np.all(trace.intents == RELAX)
    assert np.all(fraction[reach] < 0.05)  # the task asks to open; nobody drives the motor so
    pressed = np.flatnonzero(trace.button)
    assert pressed[0] == round(press[0] * 100)
    assert pressed.size == 200
    assert np.all(trace.drives[pressed] == 1)  # the firmware retracts while pressed
    # The bridge follows the override (an odd tick's features complete a block later, when
    # the last pressed tick's may already see the release).
    assert np.all(trace.commands[pressed[:-1]] == 1)
    assert fraction[pressed[-1]] > 0.95
    # The subject closes on the block: the retracted tendon holds the fingers open, and once
    # the tendon is extended again they close to a fist by the end of the carry.
    carried = spans[TaskPhase.CARRY][1] - 1
    assert trace.joint_angle_rad[pressed[-1]] < trace.joint_angle_rad[carried] - 0.5
    after = slice(pressed[-1] + 1, None)
    assert np.all(trace.commands[after] == 0)  # released: extend, then the classifier's extend
    assert fraction[-1] < 0.05
    assert run.score.spurious_motions == 1  # the press opened the hand during the grasp


def test_a_run_is_deterministic_for_a_seed_whatever_the_number_of_processes() -> None:
    config = ONE_CYCLE.model_copy(update={"methods": ("se-partial", "sm-partial")})
    alone = trial_command.run_methods(config, jobs=1)
    parallel = trial_command.run_methods(config, jobs=2)
    assert [r.method for r in alone] == [r.method for r in parallel] == list(config.methods)
    for first, second in zip(alone, parallel, strict=True):
        assert first.trace.equals(second.trace)
        assert first.score == second.score
    trace = alone[0].trace
    changed = dataclasses.replace(trace, encoder_counts=trace.encoder_counts + 1)
    assert not trace.equals(changed)  # the comparison can fail
    other = run_method(config.model_copy(update={"subject_seed": 2}), "se-partial")
    assert not other.trace.equals(trace)
    # The firmware powers up holding; from the first C frame on it drives every block.
    assert trace.drives[0] == HOLD
    assert np.all(trace.drives[1:] != HOLD)
    assert set(np.unique(trace.commands).tolist()) <= {0, 1}


def test_the_command_writes_the_table_the_json_and_a_figure(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    paths = {name: tmp_path / f"trial.{name}" for name in ("json", "md", "png")}
    code = run_cli(
        "--cycles", "1", "--methods", "se-partial", "--jobs", "1",
        "--json", str(paths["json"]), "--markdown", str(paths["md"]),
        "--figure", str(paths["png"]),
    )  # fmt: skip
    assert code == 0
    markdown = paths["md"].read_text()
    assert markdown == capsys.readouterr().out
    assert "| se-partial | " in markdown
    assert "uv run orthosis trial --subject 1 --seed 0 --cycles 1 --methods se-partial" in markdown
    document = json.loads(paths["json"].read_text())
    (result,) = document["results"]
    required = {
        "method": str,
        "motor_command_accuracy": float,
        "response_latency_s_median": float,
        "response_latency_s_p90": float,
        "spurious_motions_per_min": float,
        "oracle_updates": int,
    }
    for key, kind in required.items():
        assert isinstance(result[key], kind), key
    assert result["method"] == "se-partial"
    assert 0.0 <= result["motor_command_accuracy"] <= 1.0
    assert result["response_latency_s_median"] <= result["response_latency_s_p90"]
    assert result["responses"] + result["misses"] + result["no_motion_needed"] >= 2
    assert result["cycles"] == 1
    assert document["cycles"] == 1
    assert all(document["effects"].values())  # the subject drifts
    picture = image.imread(paths["png"])
    assert picture.shape[:2] == (1300, 1400)


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (("--button", "5:2"), "button press"),
        (("--methods", "se-partial", "--figure-method", "dssm-partial"), "not among --methods"),
        (("--cycles", "0"), "cycles"),
    ],
)
def test_a_bad_configuration_stops_with_exit_code_2(
    arguments: tuple[str, ...], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert run_cli(*arguments) == 2
    assert message in capsys.readouterr().err


def test_a_malformed_button_press_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as raised:
        run_cli("--button", "five")
    assert raised.value.code == 2
    assert "START:END" in capsys.readouterr().err
