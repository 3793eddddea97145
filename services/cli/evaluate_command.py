"""``orthosis evaluate``: train the paper's methods and ours (aligned-dssm, tracking-dssm) on
recordings and print Table II's numbers."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from orthosis.algorithm.algorithm_config import Thresholds
from orthosis.algorithm.methods import METHODS, OUR_METHODS, method_origin, parse_method
from orthosis.datasets.recording_source import SOURCE_HELP
from orthosis.errors import OrthosisError
from orthosis.model.model_file import Method, load_model
from orthosis.studies.evaluation import (
    EvaluationRow,
    evaluate,
    evaluate_model,
    summarise,
)
from orthosis.studies.metrics import json_p_value
from orthosis_services.recordings.mcap_recording import load_any_recording as load_recording

DATA_ROOT = Path(__file__).resolve().parents[2].parent / "shared" / "data"
LAB_SESSION = DATA_ROOT / "roam-orthosis" / "2022_12_14"
DEFAULT_TRAIN = LAB_SESSION / "jx_02_short.csv"
DEFAULT_TESTS = [LAB_SESSION / f"jx_{name}.csv" for name in ("00", "01", "30", "60")]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = f"A SOURCE is {SOURCE_HELP}."
    parser.add_argument(
        "--train",
        type=Path,
        metavar="SOURCE",
        help=f"labelled calibration recording (default {DEFAULT_TRAIN})",
    )
    parser.add_argument(
        "--train-full", type=Path, metavar="SOURCE", help="complete-protocol recording for se-full"
    )
    parser.add_argument("--test", type=Path, nargs="+", metavar="SOURCE", help="test recordings")
    parser.add_argument(
        "--methods",
        nargs="+",
        type=parse_method_argument,
        default=list(METHODS),
        help=f"any of {', '.join(METHODS)}",
    )
    add_ensemble_arguments(parser)
    parser.add_argument("--json", type=Path, dest="json_path", help="write results as JSON here")
    parser.add_argument(
        "--model",
        type=Path,
        help="evaluate this trained model file (orthosis train, a snapshot) instead of "
        "training; --train, --train-full, --methods, --seed and --subsets then do not apply",
    )


def add_ensemble_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of how an ensemble is drawn and thresholded, the same for every command
    that trains one (``orthosis evaluate``, ``orthosis train``)."""
    parser.add_argument("--seed", type=int, default=0, help="seed of the random ensembles (0)")
    parser.add_argument(
        "--subsets",
        type=parse_subsets,
        help='fixed feature subsets of sm-/dssm-partial, one group per learner: "0,1,2;3,5,7"',
    )
    parser.add_argument(
        "--thresholds", type=parse_thresholds, help="L^R,L^O,L^C (default 0.5,0.5,0.5)"
    )


def parse_method_argument(text: str) -> Method:
    try:
        return parse_method(text)
    except OrthosisError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def parse_subsets(text: str) -> list[list[int]]:
    try:
        groups = [[int(i) for i in group.split(",")] for group in text.split(";") if group.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--subsets {text!r}: expected '0,1,2;3,5,7'") from None
    if not groups:
        raise argparse.ArgumentTypeError("--subsets needs at least one group")
    return groups


def parse_thresholds(text: str) -> Thresholds:
    parts = text.split(",")
    try:
        values = [float(part) for part in parts]
        if len(values) != 3:
            raise ValueError
        return Thresholds(relax=values[0], open=values[1], close=values[2])
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--thresholds {text!r}: expected three numbers in 0..1, e.g. 0.5,0.5,0.5"
        ) from None


def format_table(rows: list[EvaluationRow]) -> str:
    recordings = list(dict.fromkeys(row.recording for row in rows))
    summaries = {s.method: s for s in summarise(rows)}
    header = [
        "method",
        *recordings,
        "mean ± std",
        "p (dssm-partial >)",
        "p (> dssm-partial)",
        "updates",
        "re-alignments",
    ]
    lines = [header]
    for method in dict.fromkeys(row.method for row in rows):
        cells = {row.recording: row for row in rows if row.method == method}
        summary = summaries[method]
        p = summary.p_value_vs_reference
        p_over = summary.p_value_over_reference
        lines.append(
            [
                method + (" (ours)" if method in OUR_METHODS else ""),
                *(f"{cells[r].motor_command_accuracy:.3f}" for r in recordings),
                f"{summary.mean:.3f} ± {summary.std:.3f}",
                "—" if math.isnan(p) else f"{p:.3g}",
                "—" if math.isnan(p_over) else f"{p_over:.3g}",
                str(sum(cells[r].oracle_updates for r in recordings)),
                str(sum(len(cells[r].realignments) for r in recordings)),
            ]
        )
    widths = [max(len(line[c]) for line in lines) for c in range(len(header))]
    rendered = [
        "  ".join(cell.ljust(w) for cell, w in zip(line, widths, strict=True)) for line in lines
    ]
    rendered.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(rendered)


def run(args: argparse.Namespace) -> int:
    if args.model is not None:
        return run_model_file(args)
    train_path: Path = args.train or DEFAULT_TRAIN
    test_paths: list[Path] = args.test or DEFAULT_TESTS
    if args.train is None and not DEFAULT_TRAIN.exists():
        print(
            f"orthosis evaluate: no --train given and the lab data is not at {DATA_ROOT}",
            file=sys.stderr,
        )
        return 2
    try:
        train_recording = load_recording(train_path)
        full = load_recording(args.train_full) if args.train_full else None
        tests = [load_recording(path) for path in test_paths]
        rows = evaluate(
            train_recording=train_recording,
            tests=tests,
            methods=args.methods,
            full_recording=full,
            seed=args.seed,
            subsets=args.subsets,
            thresholds=args.thresholds,
        )
    except OrthosisError as error:
        print(f"orthosis evaluate: {error}", file=sys.stderr)
        return 1
    if "se-full" in args.methods and full is None:
        print("note: se-full skipped (it needs --train-full, a complete-protocol recording)")
    print(f"motor-command accuracy, trained on {train_recording.name} (seed {args.seed})\n")
    print(format_table(rows))
    if args.json_path is not None:
        write_json(
            args.json_path,
            rows,
            {
                "train": train_recording.name,
                "train_full": full.name if full else None,
                "seed": args.seed,
            },
        )
    return 0


def run_model_file(args: argparse.Namespace) -> int:
    if not args.test:
        print("orthosis evaluate: --model needs --test recordings", file=sys.stderr)
        return 2
    try:
        model = load_model(args.model)
        rows = evaluate_model(model, [load_recording(p) for p in args.test], args.thresholds)
    except OrthosisError as error:
        print(f"orthosis evaluate: {error}", file=sys.stderr)
        return 1
    print(
        f"motor-command accuracy of {args.model} ({model.document.method}, "
        f"version {model.version})\n"
    )
    print(format_table(rows))
    if args.json_path is not None:
        write_json(args.json_path, rows, {"model": str(args.model), "model_version": model.version})
    return 0


def write_json(path: Path, rows: list[EvaluationRow], header: dict[str, object]) -> None:
    """The results document, written atomically (never half a file)."""
    document = {
        **header,
        "results": [
            {
                "method": row.method,
                "origin": method_origin(row.method),
                "recording": row.recording,
                "motor_command_accuracy": row.motor_command_accuracy,
                "oracle_updates": row.oracle_updates,
                "ticks": row.ticks,
                "realignments": [
                    {
                        "tick": event.tick,
                        "previous_shift": event.previous_shift,
                        "shift": event.shift,
                        "evidence_nats": event.evidence_nats,
                    }
                    for event in row.realignments
                ],
            }
            for row in rows
        ],
        "summary": [
            {
                "method": s.method,
                "origin": method_origin(s.method),
                "mean": s.mean,
                "std": s.std,
                "p_value_vs_dssm_partial": json_p_value(s.p_value_vs_reference),
                "p_value_over_dssm_partial": json_p_value(s.p_value_over_reference),
            }
            for s in summarise(rows)
        ],
    }
    temporary = path.with_suffix(path.suffix + ".tmp")
    temporary.write_text(json.dumps(document, indent=2))
    temporary.replace(path)
