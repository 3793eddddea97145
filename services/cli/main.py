"""Entry point of the ``orthosis`` console script."""

from __future__ import annotations

import argparse
import sys

from orthosis_services.cli import evaluate_command


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="orthosis", description="Adaptive intent inferral for a powered hand orthosis."
    )
    commands = parser.add_subparsers(dest="command", required=True)
    evaluate = commands.add_parser(
        "evaluate", help="train and evaluate the paper's methods on recordings"
    )
    evaluate_command.add_arguments(evaluate)
    evaluate.set_defaults(handler=evaluate_command.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    code: int = args.handler(args)
    return code


if __name__ == "__main__":
    sys.exit(main())
