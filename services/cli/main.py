"""Entry point of the ``orthosis`` console script: one subcommand per job."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from types import ModuleType

from orthosis_services.cli import (
    evaluate_command,
    experiment_command,
    study_command,
    train_command,
    trial_command,
)
from orthosis_services.launcher import up_command
from orthosis_services.recordings import recording_command
from orthosis_services.replay import replay_command

SUBCOMMANDS: tuple[tuple[str, ModuleType, str], ...] = (
    ("up", up_command, "start the whole system on one machine: embedded router, simulated subject"),
    ("evaluate", evaluate_command, "train and evaluate the paper's methods on recordings"),
    ("train", train_command, "train a method on a labelled recording and write a model file"),
    ("study", study_command, "run the evaluation protocols on the real data sets"),
    ("experiment", experiment_command, "the paper's study on synthetic subjects: Table II, Fig. 3"),
    ("trial", trial_command, "the paper's online functional task in closed loop, every method"),
    ("recording", recording_command, "inspect, repair or import MCAP recordings"),
    ("replay", replay_command, "publish a recording's sensor topics back into a running pipeline"),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="orthosis", description="Adaptive intent inferral for a powered hand orthosis."
    )
    commands = parser.add_subparsers(dest="command", required=True)
    for name, module, summary in SUBCOMMANDS:
        sub = commands.add_parser(name, help=summary, description=summary)
        module.add_arguments(sub)
        sub.set_defaults(handler=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    handler: Callable[[argparse.Namespace], int] = args.handler
    return handler(args)


if __name__ == "__main__":
    sys.exit(main())
