"""``orthosis trial``'s table: Markdown for people, a JSON document for programs."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from orthosis.algorithm.methods import method_origin
from orthosis_services.cli.closed_loop_trial import MethodRun, TrialConfig

COLUMNS = (
    "method",
    "motor-command accuracy",
    "latency median (s)",
    "latency p90 (s)",
    "responses / misses / no motion needed",
    "spurious motions per min",
    "handovers",
    "oracle updates",
    "re-alignments",
)


def _number(value: float, digits: int) -> str:
    return "—" if math.isnan(value) else f"{value:.{digits}f}"


def markdown_table(runs: Sequence[MethodRun]) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "| " + " | ".join("---" for _ in COLUMNS) + " |"]
    for run in runs:
        score = run.score
        name = run.method + (" (ours)" if method_origin(run.method) == "ours" else "")
        cells = [
            name,
            f"{score.motor_command_accuracy:.3f}",
            _number(score.response_latency_s_median, 2),
            _number(score.response_latency_s_p90, 2),
            f"{score.responses} / {score.misses} / {score.no_motion_needed}",
            f"{score.spurious_motions_per_min:.2f}",
            f"{score.handovers} / {score.cycles}",
            str(score.oracle_updates),
            str(score.realignments),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_report(config: TrialConfig, runs: Sequence[MethodRun], command: str) -> str:
    """The table with what produced it."""
    duration = runs[0].score.duration_s if runs else 0.0
    switches = config.effects.model_dump()
    off = [name for name, on in switches.items() if not on]
    if not off:
        effects = "every simulator effect on"
    elif len(off) == len(switches):
        effects = "every simulator effect off"
    else:
        effects = "simulator effects all on except " + ", ".join(off)
    return "\n".join(
        [
            f"Functional task (pick and handover) in closed loop: simulated subject "
            f"{config.subject_seed}, ensemble seed {config.seed}, {config.cycles} cycles "
            f"({duration:.1f} s of sensor time per method), {effects}.",
            "",
            f"`{command}`",
            "",
            markdown_table(runs),
        ]
    )


def _json_number(value: float) -> float | None:
    return None if math.isnan(value) else value


def json_document(config: TrialConfig, runs: Sequence[MethodRun], command: str) -> dict[str, Any]:
    """``{"results": [{"method", "motor_command_accuracy", …}, …]}`` plus what was run."""
    results = []
    for run in runs:
        score = run.score
        results.append(
            {
                "method": run.method,
                "origin": method_origin(run.method),
                "motor_command_accuracy": score.motor_command_accuracy,
                "response_latency_s_median": _json_number(score.response_latency_s_median),
                "response_latency_s_p90": _json_number(score.response_latency_s_p90),
                "responses": score.responses,
                "misses": score.misses,
                "no_motion_needed": score.no_motion_needed,
                "spurious_motions": score.spurious_motions,
                "spurious_motions_per_min": score.spurious_motions_per_min,
                "handovers": score.handovers,
                "cycles": score.cycles,
                "oracle_updates": score.oracle_updates,
                "realignments": score.realignments,
                "ticks": score.ticks,
                "duration_s": score.duration_s,
                "wall_time_s": run.wall_s,
            }
        )
    return {
        "command": command,
        "subject_seed": config.subject_seed,
        "seed": config.seed,
        "cycles": config.cycles,
        "thresholds": None if config.thresholds is None else config.thresholds.model_dump(),
        "effects": config.effects.model_dump(),
        "button_presses_s": [list(press) for press in config.button_presses],
        "results": results,
    }
