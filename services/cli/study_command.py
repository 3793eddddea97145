"""``orthosis study real``: the real-data study (``orthosis.studies.real_data_study``) as Markdown
tables on stdout, optionally also written as a Markdown report and a JSON document. The
methods are reported at both threshold rules: 0.5 first, then the suggested thresholds."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from orthosis.algorithm.methods import method_origin
from orthosis.algorithm.threshold_suggestion import ThresholdRule
from orthosis.errors import OrthosisError
from orthosis.studies.alignment_selection import select
from orthosis.studies.experiment import ExperimentConfig
from orthosis.studies.metrics import json_p_value
from orthosis.studies.multimodal_protocols import (
    CALIBRATION_SECONDS,
    EMG_ONLY,
    SUBJECTS,
    WITH_MOTOR,
    ViewEffect,
    view_effects,
)
from orthosis.studies.real_data_study import (
    ALWAYS_EXTEND,
    DATASETS,
    REFERENCES,
    StudyProtocol,
    StudyResult,
    StudyRow,
    Summary,
    rows_of_rule,
    run_study,
    summarise_rows,
)

DATA_ROOT = Path(__file__).resolve().parents[2].parent / "shared" / "data"
METHOD_ORDER = (
    "se-full",
    "se-partial",
    "sm-partial",
    "dssm-partial",
    "aligned-dssm",
    "tracking-dssm",
    *REFERENCES,
)
PROTOCOL_TITLES = {
    "lab-short": "Lab recordings, calibrated on jx_02_short (se-full skipped: no larger "
    "labelled portion outside the tests)",
    "lab-30s": "Lab recordings, calibrated on the first 30 s of jx_00 (se-full: its first 70 s)",
    WITH_MOTOR: "Lab multimodal sessions (dm, av), EMG e1..e8 and motor position, calibrated "
    f"on the first {CALIBRATION_SECONDS} s of {' / '.join(s.calibration for s in SUBJECTS)} "
    f"(se-full: their first {' / '.join(f'{s.full_seconds} s' for s in SUBJECTS)})",
    EMG_ONLY: "The same lab multimodal sessions and protocol, EMG e1..e8 only (motor dropped)",
    "myodisco": "MyoDisCo, calibrated on day 1 reps 0-2 (se-full: day 1 reps 0-9)",
    "cote-allard": "Côté-Allard, calibrated on cycle 0 of training0 (se-full: all of training0)",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    studies = parser.add_subparsers(dest="study", required=True, metavar="STUDY")
    real = studies.add_parser(
        "real",
        help="the four methods, two within-session ceilings and an always-extend baseline on "
        "the lab recordings, MyoDisCo and Côté-Allard",
    )
    real.add_argument(
        "--data",
        type=Path,
        default=DATA_ROOT,
        metavar="DIR",
        help=f"data folder holding roam-orthosis/, myodisco/, myoarmband/ (default {DATA_ROOT})",
    )
    real.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=[0, 1, 2],
        metavar="N",
        help="ensemble seeds of sm-/dssm-partial and ceiling-sm (default 0 1 2)",
    )
    real.add_argument(
        "--datasets",
        nargs="+",
        choices=DATASETS,
        default=list(DATASETS),
        metavar="NAME",
        help="data sets to run: lab, myodisco, myoarmband (Côté-Allard); default all",
    )
    real.add_argument(
        "--subjects", nargs="+", metavar="NAME", help="only these subjects (e.g. jx S1 Male0)"
    )
    real.add_argument(
        "--json", type=Path, dest="json_path", metavar="PATH", help="write every result as JSON"
    )
    real.add_argument("--markdown", type=Path, metavar="PATH", help="write the Markdown report")
    alignment = studies.add_parser(
        "alignment",
        help="choose aligned-dssm's detector constants on MyoDisCo day 1 without test labels",
    )
    alignment.add_argument(
        "--data", type=Path, default=DATA_ROOT, metavar="DIR", help=f"data folder ({DATA_ROOT})"
    )
    alignment.add_argument(
        "--with-synthetic",
        action="store_true",
        help="also require the grid to pass on the five synthetic subjects' test recordings",
    )


def run(args: argparse.Namespace) -> int:
    if args.study == "alignment":
        return run_alignment_selection(args.data, with_synthetic=args.with_synthetic)
    return run_real(args)


def run_alignment_selection(data: Path, *, with_synthetic: bool) -> int:
    """The grid of ``orthosis.studies.alignment_selection`` as a Markdown table, the choice last."""
    if not (data / "myodisco").is_dir():
        print(f"orthosis study alignment: no MyoDisCo folder under {data}", file=sys.stderr)
        return 2
    try:
        candidates, chosen = select(
            data,
            synthetic=ExperimentConfig() if with_synthetic else None,
            progress=lambda text: print(text, file=sys.stderr, flush=True),
        )
    except OrthosisError as error:
        print(f"orthosis study alignment: {error}", file=sys.stderr)
        return 1
    header = [
        "floor quantile",
        "allowance (nats/tick)",
        "threshold (nats)",
        "fit margin",
        "false alarms",
        "missed",
        "wrong switches",
        "mean delay (ticks)",
    ]
    body = [
        [
            f"{c.settings.floor_quantile:g}",
            f"{c.settings.allowance_nats:g}",
            f"{c.settings.threshold_nats:g}",
            "off" if c.settings.fit_margin is None else f"{c.settings.fit_margin:g}",
            str(c.false_alarms),
            str(c.missed),
            str(c.wrong_switches),
            f"{c.mean_delay_ticks:.0f}",
        ]
        for c in candidates
    ]
    print("\n".join(_table(header, body)))
    if chosen is None:
        print("\nno stable setting in the grid")
        return 1
    s = chosen.settings
    print(
        f"\nchosen: floor quantile {s.floor_quantile:g}, allowance {s.allowance_nats:g} "
        f"nats/tick, threshold {s.threshold_nats:g} nats (block {s.block_ticks} ticks), "
        f"fit margin {'off' if s.fit_margin is None else f'{s.fit_margin:g}'}; "
        f"mean delay {chosen.mean_delay_ticks:.0f} ticks"
    )
    return 0


def run_real(args: argparse.Namespace) -> int:
    """0 when the study ran (data sets without data are skipped with a message), 1 on bad
    data, 2 when no data set was found at all."""

    def progress(protocol: StudyProtocol) -> None:
        print(f"running {protocol.name} {protocol.subject}", file=sys.stderr, flush=True)

    for output in (args.markdown, args.json_path):
        if output is not None and not output.parent.is_dir():
            print(f"orthosis study real: cannot write {output}: no such folder", file=sys.stderr)
            return 1
    try:
        result = run_study(
            args.data,
            args.seeds,
            datasets=args.datasets,
            subjects=args.subjects,
            progress=progress,
        )
    except OrthosisError as error:
        print(f"orthosis study real: {error}", file=sys.stderr)
        return 1
    for message in result.skipped:
        print(f"note: {message}", file=sys.stderr)
    if not result.rows:
        print(f"orthosis study real: no data found under {args.data}", file=sys.stderr)
        return 2
    report = markdown_report(result, _command(args))
    print(report)
    try:
        if args.markdown is not None:
            _write_atomically(args.markdown, report + "\n")
        if args.json_path is not None:
            _write_atomically(args.json_path, json.dumps(json_document(result), indent=2) + "\n")
    except OSError as error:
        print(
            f"orthosis study real: cannot write {error.filename}: {error.strerror}", file=sys.stderr
        )
        return 1
    return 0


def _command(args: argparse.Namespace) -> str:
    parts = ["uv run orthosis study real", "--seeds", *map(str, args.seeds)]
    if list(args.datasets) != list(DATASETS):
        parts += ["--datasets", *args.datasets]
    if args.subjects:
        parts += ["--subjects", *args.subjects]
    return " ".join(parts)


def markdown_report(result: StudyResult, command: str) -> str:
    """Per protocol: every (subject, session), the summary, and per-subject / per-session
    means where there are several subjects."""
    seeds = ", ".join(map(str, result.seeds))
    lines = [
        f"Command: `{command}`. Motor-command accuracy; sm-/dssm-partial and ceiling-sm are "
        f"means over seeds {seeds}. Ceilings are trained on the first half of each test "
        "recording and scored on its second half.",
    ]
    lines += [f"Skipped: {message}." for message in result.skipped]
    lines += [
        'Every threshold is 0.5 unless a table says "suggested thresholds": there each method '
        "runs at the L^O = L^C that blocked cross-validation on its own training recording "
        "chose (orthosis.algorithm.threshold_suggestion; L^R 0.5); the references stay at 0.5.",
    ]
    for protocol in dict.fromkeys(row.protocol for row in result.rows):
        every = [row for row in result.rows if row.protocol == protocol]
        rows = rows_of_rule(every, "0.5")
        lines += ["", f"### {PROTOCOL_TITLES.get(protocol, protocol)}", ""]
        lines += ["Per test session:", "", *_session_table(rows)]
        lines += ["", "Over all of them:", "", *_summary_table(summarise_rows(rows))]
        subjects = list(dict.fromkeys(row.subject for row in rows))
        if len(subjects) > 1:
            lines += ["", "Per subject, mean ± std over its sessions:", ""]
            lines += _grouped_table(rows, "subject", subjects)
            sessions = list(dict.fromkeys(row.session for row in rows))
            lines += ["", "Per session, mean ± std over the subjects:", ""]
            lines += _grouped_table(rows, "session", sessions)
        suggested = rows_of_rule(every, "suggested")
        lines += ["", "With suggested thresholds, per test session:", ""]
        lines += _session_table(suggested)
        lines += ["", "With suggested thresholds, over all of them:", ""]
        lines += _summary_table(summarise_rows(suggested))
        lines += ["", "Suggested L^O = L^C per subject (one per seed):", ""]
        lines += _thresholds_table(suggested)
    effects = view_effects(rows_of_rule(result.rows, "0.5"))
    if effects:
        lines += ["", "### What the motor view adds (lab multimodal sessions)", ""]
        lines += _view_effect_table(effects)
    return "\n".join(lines)


def _thresholds_table(rows: Sequence[StudyRow]) -> list[str]:
    """The suggested L^O (= L^C) of each method and subject, seeds separated by " / "."""
    methods = [m for m in _methods(rows) if m not in REFERENCES]
    body = []
    for subject in dict.fromkeys(row.subject for row in rows):
        first = {r.method: r for r in rows if r.subject == subject and r.method in methods}
        cells = [" / ".join(f"{t[1]:.2f}" for t in first[m].seed_thresholds) for m in methods]
        body.append([subject, *cells])
    return _table(["subject", *methods], body)


def _view_effect_table(effects: Sequence[ViewEffect]) -> list[str]:
    """Per method (and ceiling) and test session: EMG + motor against EMG only."""
    header = [
        "subject",
        "session",
        "method",
        "accuracy with / without motor",
        "gain",
        "recall open with / without",
        "recall close with / without",
        "oracle updates with / without",
    ]
    body = [
        [
            e.subject,
            e.session,
            e.method,
            f"{e.accuracy[0]:.3f} / {e.accuracy[1]:.3f}",
            f"{e.accuracy_gain:+.3f}",
            f"{e.open_recall[0]:.2f} / {e.open_recall[1]:.2f}",
            f"{e.close_recall[0]:.2f} / {e.close_recall[1]:.2f}",
            f"{e.oracle_updates[0]:.1f} / {e.oracle_updates[1]:.1f}",
        ]
        for e in effects
        if e.method != ALWAYS_EXTEND  # the same labels, so the same score, in both variants
    ]
    return _table(header, body)


def _methods(rows: Sequence[StudyRow]) -> list[str]:
    present = {row.method for row in rows}
    return [method for method in METHOD_ORDER if method in present]


def _table(header: Sequence[str], body: Sequence[Sequence[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "| " + " | ".join("---" for _ in header) + " |",
        *("| " + " | ".join(line) + " |" for line in body),
    ]


def _session_table(rows: Sequence[StudyRow]) -> list[str]:
    methods = _methods(rows)
    header = [
        "subject",
        "session",
        *methods,
        "dssm updates",
        "dssm recall open / close",
        "aligned re-alignments",
    ]
    body = []
    for key in dict.fromkeys((row.subject, row.session) for row in rows):
        cells = {row.method: row for row in rows if (row.subject, row.session) == key}
        dssm = cells["dssm-partial"]
        body.append(
            [
                *key,
                *(f"{cells[m].accuracy:.3f}" if m in cells else "—" for m in methods),
                f"{dssm.oracle_updates:.1f}",
                f"{dssm.intent_recall[1]:.2f} / {dssm.intent_recall[2]:.2f}",
                f"{cells['aligned-dssm'].realignments:.1f}" if "aligned-dssm" in cells else "—",
            ]
        )
    return _table(header, body)


def _summary_table(summaries: Sequence[Summary]) -> list[str]:
    order = {method: i for i, method in enumerate(METHOD_ORDER)}
    body = [
        [
            s.method,
            f"{s.mean:.3f} ± {s.std:.3f}",
            f"{s.second_half_mean:.3f}",
            _p(s.p_value_vs_reference),
            _p(s.p_value_over_reference),
            _p(s.p_paired_over_reference),
            str(s.count),
        ]
        for s in sorted(summaries, key=lambda s: order.get(s.method, len(order)))
    ]
    header = [
        "method",
        "mean ± std",
        "2nd-half mean",
        "p (dssm-partial >)",
        "p (> dssm-partial)",
        "paired p (> dssm-partial)",
        "n",
    ]
    return _table(header, body)


def _p(value: float) -> str:
    return "—" if math.isnan(value) else f"{value:.3g}"


def _grouped_table(rows: Sequence[StudyRow], field: str, groups: Sequence[str]) -> list[str]:
    """Mean ± std per method over the rows of each subject (or each session)."""
    methods = _methods(rows)
    body = []
    for group in groups:
        chosen = [row for row in rows if getattr(row, field) == group]
        summaries = {s.method: s for s in summarise_rows(chosen)}
        body.append(
            [group, *(f"{summaries[m].mean:.3f} ± {summaries[m].std:.3f}" for m in methods)]
        )
    return _table([field, *methods], body)


def json_document(result: StudyResult) -> dict[str, object]:
    """Every row (each with its ``threshold_rule``); ``summary`` at 0.5 as before and
    ``summary_suggested`` at the suggested thresholds (the references at 0.5 in both)."""
    protocols = list(dict.fromkeys(row.protocol for row in result.rows))

    def summaries(rule: ThresholdRule) -> dict[str, list[dict[str, object]]]:
        return {
            protocol: [
                {
                    **dataclasses.asdict(s),
                    "origin": method_origin(s.method),
                    "p_value_vs_reference": json_p_value(s.p_value_vs_reference),
                    "p_value_over_reference": json_p_value(s.p_value_over_reference),
                    "p_paired_over_reference": json_p_value(s.p_paired_over_reference),
                }
                for s in summarise_rows(
                    rows_of_rule([row for row in result.rows if row.protocol == protocol], rule)
                )
            ]
            for protocol in protocols
        }

    return {
        "seeds": list(result.seeds),
        "skipped": list(result.skipped),
        "results": [dataclasses.asdict(row) for row in result.rows],
        "summary": summaries("0.5"),
        "summary_suggested": summaries("suggested"),
    }


def _write_atomically(path: Path, text: str) -> None:
    temporary = path.with_suffix(path.suffix + ".tmp")
    temporary.write_text(text)
    temporary.replace(path)
