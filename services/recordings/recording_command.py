"""``orthosis recording {info,repair,import}``: inspect a recording, salvage a damaged one,
turn a lab CSV or a gesture data-set session into a recording."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

from orthosis.datasets.recording_source import SOURCE_HELP
from orthosis_services.recordings.dataset_import import import_source
from orthosis_services.recordings.errors import RecordingsError
from orthosis_services.recordings.mcap_reader import read_mcap
from orthosis_services.recordings.recording_info import format_info, summarise
from orthosis_services.recordings.repair import repair

PROG = "orthosis recording"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="action", required=True)
    info = actions.add_parser("info", help="topics, rates, durations, model versions, accuracy")
    info.add_argument("file", type=Path, metavar="FILE")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    fix = actions.add_parser(
        "repair", help="salvage every complete message of an unfinished or damaged recording"
    )
    fix.add_argument("file", type=Path, metavar="FILE")
    fix.add_argument(
        "--output", type=Path, metavar="FILE", help="default: FILE's stem + .repaired.mcap"
    )
    into = actions.add_parser(
        "import",
        help="a lab CSV or a gesture data-set session as a recording",
        epilog=f"A SOURCE is {SOURCE_HELP}.",
    )
    into.add_argument("source", metavar="SOURCE")
    into.add_argument("--output", type=Path, metavar="FILE", required=True)
    into.add_argument("--device", default="lab1", help="device id to record under (lab1)")


def run(args: argparse.Namespace) -> int:
    try:
        if args.action == "info":
            info = summarise(read_mcap(args.file))
            if args.json:
                print(json.dumps(asdict(info), indent=2))
            else:
                print(format_info(info))
        elif args.action == "repair":
            result = repair(args.file, args.output)
            state = "was complete" if result.was_complete else f"was damaged: {result.damage}"
            print(
                f"{result.output}: {result.messages} messages salvaged from {result.source} "
                f"({result.bytes_read} of {result.size_bytes} bytes read; the source {state})"
            )
        else:
            imported = import_source(args.source, args.output, device=args.device)
            counts = ", ".join(f"{key} {n}" for key, n in sorted(imported.messages.items()))
            print(f"{imported.path}: {imported.duration_s:.2f} s of {imported.source}: {counts}")
    except RecordingsError as error:
        print(f"{PROG} {args.action}: {error}", file=sys.stderr)
        return 1
    return 0
