"""``python -m tests.soak --minutes N --devices K --json PATH``: a soak of the whole system
(``tests.soak.run``); prints the figures and writes them as JSON."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
from pathlib import Path
from typing import cast, get_args

from tests.soak.faults import Fault, FaultKind
from tests.soak.run import KILLABLE, SoakPlan, run_soak


def parse_fault(text: str) -> Fault:
    """``KIND:SERVICE[+SERVICE...][:SECONDS]``, e.g. ``kill:gateway+standardiser`` or
    ``freeze:inference:2``."""
    kind, _, rest = text.partition(":")
    named, _, seconds = rest.partition(":")
    services = tuple(named.split("+"))
    if kind not in get_args(FaultKind) or not named:
        raise argparse.ArgumentTypeError(
            f"fault {text!r} is not KIND:SERVICE[+SERVICE...][:SECONDS] (kill, freeze, starve)"
        )
    if unknown := sorted(set(services) - set(KILLABLE)):
        raise argparse.ArgumentTypeError(f"fault {text!r}: no service {unknown} (of {KILLABLE})")
    try:
        duration = float(seconds) if seconds else 0.0
    except ValueError:
        raise argparse.ArgumentTypeError(f"fault {text!r}: {seconds!r} is not seconds") from None
    return Fault(cast(FaultKind, kind), services, duration)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.soak", description=__doc__)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--devices", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0, help="of the faults and the actions")
    parser.add_argument("--faults", type=int, default=None, help="how many (one per 45 s)")
    parser.add_argument(
        "--fault", type=parse_fault, action="append", metavar="KIND:SERVICE[+SERVICE][:S]",
        help="inject these, in this order, instead of a random schedule (repeatable)",
    )  # fmt: skip
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the figures here")
    parser.add_argument("--keep", type=Path, metavar="DIR", help="run here and keep it")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    plan = SoakPlan(
        args.minutes, args.devices, args.seed, fault_count=args.faults, faults=args.fault
    )
    with tempfile.TemporaryDirectory(prefix="soak-") as scratch:
        run_dir = args.keep or Path(scratch) / "run"
        figures = run_soak(plan, run_dir)
    text = json.dumps(figures, indent=2)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
