"""``orthosis train``: train one of the paper's methods on a labelled recording and write the
model file the services load with ``--model``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from orthosis.algorithm.algorithm_config import AlgorithmConfig
from orthosis.algorithm.methods import METHODS, SUPERVISED_EMG, train
from orthosis.errors import OrthosisError
from orthosis.model.model_file import save_model
from orthosis_services.cli.evaluate_command import (
    add_ensemble_arguments,
    parse_method_argument,
)
from orthosis_services.recordings.mcap_recording import load_any_recording as load_recording

PROG = "orthosis train"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--train",
        type=Path,
        required=True,
        metavar="SOURCE",
        help="labelled recording, as orthosis evaluate reads it (e.g. a lab .csv)",
    )
    parser.add_argument(
        "--method",
        type=parse_method_argument,
        required=True,
        help=f"one of {', '.join(METHODS)}",
    )
    add_ensemble_arguments(parser)
    parser.add_argument(
        "-o", "--output", type=Path, required=True, metavar="MODEL", help="model file to write"
    )


def run(args: argparse.Namespace) -> int:
    """Train and write; 0 on success, 1 on bad data or an unwritable output, 2 on bad usage.
    Nothing is written unless training succeeded."""
    output: Path = args.output
    if args.subsets is not None and args.method in SUPERVISED_EMG:
        return _fail(f"--subsets applies to sm-partial and dssm-partial, not {args.method}", 2)
    if not output.parent.is_dir():
        return _fail(f"cannot write {output}: directory {output.parent} does not exist", 1)
    if output.resolve() == Path(args.train).resolve():
        return _fail(f"refusing to overwrite the training recording {output}", 2)
    algorithm = AlgorithmConfig()
    if args.thresholds is not None:
        algorithm = algorithm.model_copy(update={"thresholds": args.thresholds})
    try:
        recording = load_recording(args.train)
        model = train(
            args.method, recording, seed=args.seed, subsets=args.subsets, algorithm=algorithm
        )
        save_model(model, output)
    except OrthosisError as error:
        return _fail(str(error), 1)
    except OSError as error:  # an unreadable recording or an unwritable output
        return _fail(f"{error.filename or output}: {error.strerror or error}", 1)
    subsets = "; ".join(",".join(map(str, subset)) for subset in model.ensemble.subsets)
    print(
        f"wrote {output}: {model.document.method}, {model.ensemble.size} learner(s) "
        f"[{subsets}] over {', '.join(model.feature_names)}; trained on {recording.name} "
        f"({recording.n_ticks} ticks, seed {args.seed})"
    )
    return 0


def _fail(message: str, code: int) -> int:
    print(f"{PROG}: {message}", file=sys.stderr)
    return code
