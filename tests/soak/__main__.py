"""``python -m tests.soak --minutes N --devices K --json PATH``: a soak of the whole system
(``tests.soak.run``); prints the figures and writes them as JSON."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
from pathlib import Path

from tests.soak.run import SoakPlan, run_soak


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.soak", description=__doc__)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--devices", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0, help="of the faults and the actions")
    parser.add_argument("--faults", type=int, default=None, help="how many (one per 45 s)")
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the figures here")
    parser.add_argument("--keep", type=Path, metavar="DIR", help="run here and keep it")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    plan = SoakPlan(args.minutes, args.devices, args.seed, fault_count=args.faults)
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
