"""Table II of the paper from the synthetic experiment (``orthosis.studies.experiment``): per method
and subject the mean ± sample std of motor-command accuracy over the test recordings, the
average over all of them, and the one-sided Wilcoxon rank-sum p-value of "DSSM-partial is
better" against each method on the pooled results; per ensemble seed and over seeds, at
both threshold rules (0.5 and suggested), as Markdown and as a JSON document."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from orthosis.algorithm.methods import METHODS
from orthosis.algorithm.threshold_suggestion import THRESHOLD_RULES, ThresholdRule
from orthosis.model.model_file import Method
from orthosis.studies.evaluation import REFERENCE_METHOD, EvaluationRow, MethodSummary, summarise
from orthosis.studies.experiment import SEEDED_METHODS, ExperimentResult, ExperimentRow, seed_means
from orthosis.studies.metrics import json_p_value

DISPLAY_NAMES: dict[Method, str] = {
    "se-full": "SE-full",
    "se-partial": "SE-partial",
    "sm-partial": "SM-partial",
    "dssm-partial": "DSSM-partial",
    "aligned-dssm": "Aligned-DSSM (ours)",
    "tracking-dssm": "Tracking-DSSM (ours)",
}


@dataclass(frozen=True)
class TableII:
    """``cells[(method, subject)]`` and ``pooled[method]`` are ``MethodSummary``s (mean,
    std, p of dssm-partial > method; NaN p inside a subject, where it is not reported)."""

    title: str
    subjects: tuple[str, ...]
    methods: tuple[Method, ...]
    cells: dict[tuple[Method, str], MethodSummary]
    pooled: dict[Method, MethodSummary]
    dssm_updates_per_recording: float
    threshold_rule: ThresholdRule = "0.5"


def _evaluation_rows(rows: Sequence[ExperimentRow]) -> list[EvaluationRow]:
    return [
        EvaluationRow(r.method, f"{r.subject} test {r.test}", r.accuracy, r.oracle_updates, r.ticks)
        for r in rows
    ]


def table_ii(
    rows: Sequence[ExperimentRow], title: str, threshold_rule: ThresholdRule = "0.5"
) -> TableII:
    """The table over ``rows``, which hold one result per (subject, test, method), all at
    ``threshold_rule``."""
    subjects = tuple(dict.fromkeys(r.subject for r in rows))
    present = {r.method for r in rows}
    methods = tuple(m for m in METHODS if m in present)
    cells = {}
    for subject in subjects:
        for summary in summarise(_evaluation_rows([r for r in rows if r.subject == subject])):
            cells[(summary.method, subject)] = summary
    pooled = {s.method: s for s in summarise(_evaluation_rows(rows))}
    updates = [r.oracle_updates for r in rows if r.method == REFERENCE_METHOD]
    mean_updates = float(np.mean(updates)) if updates else 0.0
    return TableII(title, subjects, methods, cells, pooled, mean_updates, threshold_rule)


def rows_of_seed(rows: Sequence[ExperimentRow], seed: int) -> list[ExperimentRow]:
    """The se methods' rows and the seeded methods' rows of ensemble ``seed``."""
    return [r for r in rows if r.seed is None or r.seed == seed]


def rows_of_rule(rows: Sequence[ExperimentRow], rule: ThresholdRule) -> list[ExperimentRow]:
    return [r for r in rows if r.threshold_rule == rule]


def tables(result: ExperimentResult) -> list[TableII]:
    """Per threshold rule (0.5 first): one table per ensemble seed, then one over seeds (seed
    means per test recording). The 0.5 tables keep their titles; the others name the rule."""
    seeds = result.config.seeds
    out = []
    for rule in THRESHOLD_RULES:
        rows = rows_of_rule(result.rows, rule)
        suffix = "" if rule == "0.5" else ", suggested thresholds"
        out += [table_ii(rows_of_seed(rows, s), f"ensemble seed {s}{suffix}", rule) for s in seeds]
        if len(seeds) > 1:
            seeds_text = ", ".join(map(str, seeds))
            title = f"mean over ensemble seeds {seeds_text}{suffix}"
            out.append(table_ii(seed_means(rows), title, rule))
    return out


def _percent(value: float) -> str:
    return f"{100 * value:.1f}"


def _p_text(p: float) -> str:
    return "—" if math.isnan(p) else f"{p:.2g}"


def markdown_table(table: TableII) -> list[str]:
    """The table in the paper's form: accuracy in %, the best mean of each column in bold."""
    header = ["Controls", *table.subjects, "Average", "p-value w/ DSSM-partial"]
    columns = [*table.subjects, "Average"]

    def mean(method: Method, column: str) -> float:
        if column == "Average":
            return table.pooled[method].mean
        return table.cells[(method, column)].mean

    best = {c: max(mean(m, c) for m in table.methods) for c in columns}
    lines = [
        "| " + " | ".join(header) + " |",
        "| " + " | ".join(["---"] + ["---:"] * (len(header) - 1)) + " |",
    ]
    for method in table.methods:
        cells = []
        for column in columns:
            summary = table.pooled[method] if column == "Average" else table.cells[(method, column)]
            text = _percent(summary.mean)
            if column != "Average":
                text += f" ± {_percent(summary.std)}"
            cells.append(f"**{text}**" if mean(method, column) == best[column] else text)
        p = table.pooled[method].p_value_vs_reference
        lines.append(f"| {DISPLAY_NAMES[method]} | " + " | ".join([*cells, _p_text(p)]) + " |")
    for method in table.methods:
        over = table.pooled[method].p_value_over_reference
        if not math.isnan(over):
            lines.append(
                f"\n{DISPLAY_NAMES[method]} > DSSM-partial: one-sided rank-sum p = {_p_text(over)}."
            )
    return lines


def spread_table(result: ExperimentResult, rule: ThresholdRule = "0.5") -> list[str]:
    """The seeded methods' average accuracy per ensemble seed, with the range over seeds."""
    seeds = result.config.seeds
    rows = rows_of_rule(result.rows, rule)
    header = ["method", *(f"seed {s}" for s in seeds), "mean over seeds", "range"]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(["---"] * len(header)) + " |"]
    for method in SEEDED_METHODS:
        per_seed = [
            float(np.mean([r.accuracy for r in rows if r.method == method and r.seed == s]))
            for s in seeds
        ]
        lines.append(
            f"| {DISPLAY_NAMES[method]} | "
            + " | ".join(_percent(v) for v in per_seed)
            + f" | {_percent(float(np.mean(per_seed)))}"
            + f" | {_percent(min(per_seed))}–{_percent(max(per_seed))} |"
        )
    return lines


def markdown_report(result: ExperimentResult, command: str, figure_path: str | None) -> str:
    config = result.config
    off = [name for name, on in config.effects.model_dump().items() if not on]
    lines = [
        f"Command: `{command}` ({result.seconds:.1f} s). {config.subjects} synthetic subjects "
        f"(simulator seeds {config.first_subject_seed}–"
        f"{config.first_subject_seed + config.subjects - 1}), {config.test_recordings} "
        f"complete test recordings each, EMG {config.emg_kind}; simulator effects "
        + (f"off: {', '.join(off)}." if off else "all on."),
        "Motor-command accuracy in %, mean ± sample std over the test recordings; p: "
        "one-sided Wilcoxon rank-sum test of DSSM-partial > the method on all subjects' "
        "test recordings pooled.",
        "Suggested thresholds: each model's L^O = L^C chosen by blocked cross-validation on "
        "its own training recording (orthosis.algorithm.threshold_suggestion), L^R 0.5; the "
        "tables without that note use 0.5 for every threshold.",
    ]
    for table in tables(result):
        lines += ["", f"#### Table II, {table.title}", "", *markdown_table(table)]
        lines += [
            "",
            f"DSSM-partial: {table.dssm_updates_per_recording:.1f} oracle updates per test "
            "recording on average.",
        ]
    if len(config.seeds) > 1:
        lines += ["", "#### Spread over ensemble seeds (average over all test recordings)", ""]
        lines += spread_table(result)
        lines += ["", "With suggested thresholds:", ""]
        lines += spread_table(result, "suggested")
    if figure_path is not None and result.figure is not None:
        shown = result.figure
        lines += [
            "",
            f"Fig. 3: `{figure_path}` (subject {shown.subject}, test recording {shown.test}, "
            f"ensemble seed {shown.seed}).",
        ]
    return "\n".join(lines)


def _summary_json(summary: MethodSummary) -> dict[str, object]:
    p = summary.p_value_vs_reference
    return {
        "mean": summary.mean,
        "std": summary.std,
        "p_value_vs_dssm_partial": json_p_value(p),
    }


def json_document(result: ExperimentResult, command: str) -> dict[str, object]:
    """Every result row, every table and the figure's summary, JSON-ready."""
    figure = result.figure
    return {
        "command": command,
        "runtime_s": result.seconds,
        "config": result.config.model_dump(mode="json"),
        "rows": [dataclasses.asdict(row) for row in result.rows],
        "tables": [
            {
                "title": table.title,
                "threshold_rule": table.threshold_rule,
                "subjects": {
                    subject: {
                        method: _summary_json(table.cells[(method, subject)])
                        for method in table.methods
                    }
                    for subject in table.subjects
                },
                "pooled": {m: _summary_json(table.pooled[m]) for m in table.methods},
                "dssm_updates_per_recording": table.dssm_updates_per_recording,
            }
            for table in tables(result)
        ],
        "figure": None
        if figure is None
        else {
            "subject": figure.subject,
            "test": figure.test,
            "seed": figure.seed,
            "accuracies": figure.accuracies,
            "oracle_updates": len(figure.update_ticks),
        },
    }
