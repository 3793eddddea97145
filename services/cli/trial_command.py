"""``orthosis trial``: the paper's online functional task (pick and handover) in closed loop
against the simulated subject, for each method (``closed_loop_trial``). Prints a Markdown
table; ``--json``, ``--markdown`` and ``--figure`` write the results, the table and a figure
of one run."""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from pydantic import ValidationError

from orthosis.algorithm.methods import METHODS
from orthosis.model.model_file import Method
from orthosis.sim.drift_effects import SimulatorEffects
from orthosis_services.cli.closed_loop_trial import (
    MethodRun,
    TrialConfig,
    run_method,
    tendon_range,
)
from orthosis_services.cli.evaluate_command import parse_method_argument, parse_thresholds
from orthosis_services.cli.trial_figure import write_trial_figure
from orthosis_services.cli.trial_report import json_document, markdown_report

DEFAULT_JOBS = 2
DEFAULT_FIGURE_METHOD: Method = "dssm-partial"  # the method the paper ran the task with

# The integer options, each default read once from TrialConfig: (config field, flag, help).
COUNT_OPTIONS: tuple[tuple[str, str, str], ...] = (
    ("subject_seed", "--subject", "simulator seed of the subject"),
    ("seed", "--seed", "seed of the random ensembles (sm-/dssm-partial, aligned-dssm)"),
    ("cycles", "--cycles", "pick-and-handover cycles of the task (about 11 s each)"),
)


def parse_press(text: str) -> tuple[float, float]:
    try:
        start, end = (float(part) for part in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--button {text!r}: expected START:END in seconds of task time, e.g. 20:23"
        ) from None
    return start, end


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = TrialConfig()
    for field, flag, text in COUNT_OPTIONS:
        default = getattr(defaults, field)
        parser.add_argument(
            flag, dest=field, type=int, default=default, metavar="N",
            help=f"{text} (default {default})",
        )  # fmt: skip
    parser.add_argument(
        "--methods",
        nargs="+",
        type=parse_method_argument,
        default=list(METHODS),
        help=f"any of {', '.join(METHODS)} (default all)",
    )
    parser.add_argument(
        "--thresholds", type=parse_thresholds, help="L^R,L^O,L^C (default: the model's, 0.5 each)"
    )
    parser.add_argument(
        "--without",
        nargs="+",
        choices=SimulatorEffects.names(),
        default=[],
        metavar="EFFECT",
        help="switch simulator effects off (default: every drift on): "
        + ", ".join(SimulatorEffects.names()),
    )
    parser.add_argument(
        "--button",
        type=parse_press,
        action="append",
        default=[],
        metavar="START:END",
        help="press the emergency button from START to END s of task time (repeatable)",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=DEFAULT_JOBS,
        metavar="N",
        help=f"methods run in parallel processes (default {DEFAULT_JOBS}; results are the same)",
    )
    parser.add_argument("--json", type=Path, dest="json_path", help="write the results as JSON")
    parser.add_argument("--markdown", type=Path, help="write the table as Markdown")
    parser.add_argument("--figure", type=Path, help="write a figure of one run (PNG)")
    parser.add_argument(
        "--figure-method",
        type=parse_method_argument,
        help=f"the run the figure shows (default {DEFAULT_FIGURE_METHOD}, else the first)",
    )


def _command(args: argparse.Namespace, config: TrialConfig) -> str:
    parts = ["uv run orthosis trial"]
    for field, flag, _ in COUNT_OPTIONS:
        parts += [flag, str(getattr(config, field))]
    if tuple(config.methods) != METHODS:
        parts += ["--methods", *config.methods]
    if config.thresholds is not None:
        parts += ["--thresholds", ",".join(f"{t:g}" for t in config.thresholds.as_tuple())]
    if args.without:
        parts += ["--without", *args.without]
    for start, end in config.button_presses:
        parts += ["--button", f"{start:g}:{end:g}"]
    return " ".join(parts)


def run_methods(config: TrialConfig, jobs: int) -> list[MethodRun]:
    """Every method of ``config``, in its order; in ``jobs`` processes when above 1 (each
    run is independent and deterministic, so the results do not depend on ``jobs``)."""
    if jobs <= 1 or len(config.methods) == 1:
        return [run_method(config, method) for method in config.methods]
    # fork where there is one: the workers start at once with everything imported (spawn
    # would import it all again in each); nothing here holds a session, a lock or a thread
    # of ours that a child could inherit half-way.
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    context = multiprocessing.get_context(method)
    with ProcessPoolExecutor(min(jobs, len(config.methods)), mp_context=context) as pool:
        return list(pool.map(run_method, [config] * len(config.methods), config.methods))


def _figure_run(runs: Sequence[MethodRun], chosen: Method | None) -> MethodRun | None:
    wanted = chosen if chosen is not None else DEFAULT_FIGURE_METHOD
    for run in runs:
        if run.method == wanted:
            return run
    return runs[0] if chosen is None and runs else None


def run(args: argparse.Namespace) -> int:
    """0 when the trial ran and every file was written; 1 when a file could not be written;
    2 on a bad configuration."""
    try:
        config = TrialConfig(
            subject_seed=args.subject_seed,
            seed=args.seed,
            cycles=args.cycles,
            methods=tuple(dict.fromkeys(args.methods)),
            thresholds=args.thresholds,
            effects=SimulatorEffects(**dict.fromkeys(args.without, False)),
            button_presses=tuple(args.button),
        )
    except ValidationError as error:
        first = error.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "config"
        print(f"orthosis trial: {where}: {first['msg']}", file=sys.stderr)
        return 2
    if args.figure_method is not None and args.figure_method not in config.methods:
        print(
            f"orthosis trial: --figure-method {args.figure_method} is not among --methods",
            file=sys.stderr,
        )
        return 2
    started = time.perf_counter()
    runs = run_methods(config, args.jobs)
    command = _command(args, config)
    report = markdown_report(config, runs, command)
    try:
        if args.json_path is not None:
            document = json_document(config, runs, command)
            _write_atomically(args.json_path, json.dumps(document, indent=2) + "\n")
        if args.markdown is not None:
            _write_atomically(args.markdown, report + "\n")
        shown = _figure_run(runs, args.figure_method)
        if args.figure is not None and shown is not None:
            figure_path: Path = args.figure
            temporary = figure_path.with_name(figure_path.name + ".tmp.png")
            write_trial_figure(
                shown.trace,
                shown.score,
                config.task(),
                tendon_range(config.subject()),
                temporary,
                title=f"Functional task, simulated subject {config.subject_seed}",
            )
            temporary.replace(figure_path)
    except OSError as error:
        print(f"orthosis trial: cannot write {error.filename}: {error.strerror}", file=sys.stderr)
        return 1
    print(report)
    wall = ", ".join(f"{r.method} {r.wall_s:.1f} s" for r in runs)
    print(f"ran in {time.perf_counter() - started:.1f} s ({wall})", file=sys.stderr)
    return 0


def _write_atomically(path: Path, text: str) -> None:
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(text)
    temporary.replace(path)
