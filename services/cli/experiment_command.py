"""``orthosis experiment``: the paper's study on synthetic subjects
(``orthosis.studies.experiment``). Writes Table II as Markdown and JSON and Fig. 3 as a PNG
into the output folder, and prints the Markdown."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pydantic import ValidationError

from orthosis.errors import InvalidInputError
from orthosis.sim.drift_effects import SimulatorEffects
from orthosis.studies.experiment import ExperimentConfig, check_figure_choice, run_experiment
from orthosis.studies.experiment_report import json_document, markdown_report
from orthosis_services.cli.experiment_figure import write_figure_3

DEFAULT_OUTPUT_DIR = Path("artefacts") / "experiment"
TABLE_MARKDOWN, TABLE_JSON, FIGURE_PNG = "table2.md", "table2.json", "fig3-synthetic.png"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = ExperimentConfig()
    counts = {
        "subjects": "number of synthetic subjects",
        "test_recordings": "complete test recordings per subject",
        "first_subject_seed": "simulator seed of S1; S2 gets the next, and so on",
    }
    for name, text in counts.items():
        default = getattr(defaults, name)
        parser.add_argument(
            "--" + name.replace("_", "-"),
            type=int,
            default=default,
            metavar="N",
            help=f"{text} (default {default})",
        )
    parser.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=list(defaults.seeds),
        metavar="N",
        help="ensemble seeds of sm-/dssm-partial (default 0 1 2)",
    )
    parser.add_argument(
        "--output-dir",
        type=Path,
        default=DEFAULT_OUTPUT_DIR,
        metavar="DIR",
        help=f"folder for {TABLE_MARKDOWN}, {TABLE_JSON}, {FIGURE_PNG} "
        f"(default {DEFAULT_OUTPUT_DIR}, created if missing)",
    )
    parser.add_argument(
        "--emg-kind",
        choices=["envelope", "raw"],
        default=defaults.emg_kind,
        help="the Myo's 50 Hz envelope stream or 200 Hz raw EMG (default envelope)",
    )
    parser.add_argument(
        "--without",
        nargs="+",
        choices=SimulatorEffects.names(),
        default=[],
        metavar="EFFECT",
        help="switch simulator effects off: " + ", ".join(SimulatorEffects.names()),
    )
    parser.add_argument(
        "--figure-subject",
        type=int,
        metavar="N",
        help="subject shown in Fig. 3, 1-based (default the last, as the paper's S5)",
    )
    parser.add_argument(
        "--figure-test",
        type=int,
        default=1,
        metavar="N",
        help="test recording shown in Fig. 3, 1-based (default 1)",
    )


def _command(args: argparse.Namespace) -> str:
    parts = ["uv run orthosis experiment", "--subjects", str(args.subjects)]
    parts += ["--seeds", *map(str, args.seeds), "--output-dir", str(args.output_dir)]
    defaults = ExperimentConfig()
    if args.test_recordings != defaults.test_recordings:
        parts += ["--test-recordings", str(args.test_recordings)]
    if args.first_subject_seed != defaults.first_subject_seed:
        parts += ["--first-subject-seed", str(args.first_subject_seed)]
    if args.emg_kind != defaults.emg_kind:
        parts += ["--emg-kind", args.emg_kind]
    if args.without:
        parts += ["--without", *args.without]
    return " ".join(parts)


def run(args: argparse.Namespace) -> int:
    """0 when the study ran and every file was written; 1 when a file could not be
    written; 2 on a bad configuration."""
    try:
        config = ExperimentConfig(
            subjects=args.subjects,
            seeds=tuple(args.seeds),
            test_recordings=args.test_recordings,
            first_subject_seed=args.first_subject_seed,
            emg_kind=args.emg_kind,
            effects=SimulatorEffects(**dict.fromkeys(args.without, False)),
        )
    except ValidationError as error:
        first = error.errors()[0]
        where = ".".join(str(part) for part in first["loc"])
        print(f"orthosis experiment: {where}: {first['msg']}", file=sys.stderr)
        return 2
    try:
        check_figure_choice(config, args.figure_subject, args.figure_test)
    except InvalidInputError as error:
        print(f"orthosis experiment: {error}", file=sys.stderr)
        return 2
    output: Path = args.output_dir
    try:
        output.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        print(f"orthosis experiment: cannot create {output}: {error.strerror}", file=sys.stderr)
        return 1

    def progress(message: str) -> None:
        print(f"running {message}", file=sys.stderr, flush=True)

    result = run_experiment(
        config, figure_subject=args.figure_subject, figure_test=args.figure_test, progress=progress
    )
    command = _command(args)
    figure_path = output / FIGURE_PNG
    report = markdown_report(result, command, str(figure_path))
    try:
        _write_atomically(output / TABLE_MARKDOWN, report + "\n")
        document = json_document(result, command)
        _write_atomically(output / TABLE_JSON, json.dumps(document, indent=2) + "\n")
        if result.figure is not None:
            temporary = figure_path.with_suffix(".tmp.png")
            write_figure_3(result.figure, temporary)
            temporary.replace(figure_path)
    except OSError as error:
        print(
            f"orthosis experiment: cannot write {error.filename}: {error.strerror}", file=sys.stderr
        )
        return 1
    print(report)
    print(
        f"wrote {output / TABLE_MARKDOWN}, {output / TABLE_JSON}, {figure_path} "
        f"in {result.seconds:.1f} s",
        file=sys.stderr,
    )
    return 0


def _write_atomically(path: Path, text: str) -> None:
    temporary = path.with_suffix(path.suffix + ".tmp")
    temporary.write_text(text)
    temporary.replace(path)
