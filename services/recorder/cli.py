"""Command line of the recorder:
``python -m orthosis_services.recorder --device d1 --directory recordings/``."""

from __future__ import annotations

import argparse
from pathlib import Path

from orthosis_services.bus import (
    add_service_arguments,
    parse_service_settings,
    run_service,
)
from orthosis_services.recorder.service import SERVICE, Recorder
from orthosis_services.recorder.settings import RecorderSettings


def build_parser() -> argparse.ArgumentParser:
    # SUPPRESS: only arguments actually given override the environment and the settings file.
    parser = argparse.ArgumentParser(
        prog="orthosis-recorder",
        description="Record everything of one or more devices into an MCAP file "
        "(JSON schemas, JSON messages); finishes the file on SIGTERM/SIGINT.",
        argument_default=argparse.SUPPRESS,
    )
    parser.add_argument(
        "--device", dest="devices", action="append", metavar="ID",
        help="device to record, repeatable (env ORTHOSIS_RECORDER_DEVICES=d1,d2)",
    )  # fmt: skip
    parser.add_argument(
        "--key-expression", dest="key_expressions", action="append", metavar="KEYEXPR",
        help="record only this (e.g. orthosis/d1/sensors/**), repeatable; default everything "
        "of the devices",
    )  # fmt: skip
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--output", type=Path, metavar="FILE", help="the MCAP file to write (never overwritten)"
    )
    where.add_argument(
        "--directory", type=Path, metavar="DIR",
        help="write <devices>_<UTC time>.mcap into DIR (created if missing)",
    )  # fmt: skip
    parser.add_argument(
        "--chunk-size-bytes", type=int, metavar="N",
        help="close a compressed chunk after N bytes of records (65536): a crash loses one chunk",
    )  # fmt: skip
    parser.add_argument(
        "--flush-interval-s", type=float, metavar="S",
        help="close the open chunk and flush the file at least this often (1)",
    )  # fmt: skip
    parser.add_argument(
        "--rotate-size-bytes", type=int, metavar="N",
        help="start a new file (<name>.part002.mcap, ...) once the current one holds N bytes",
    )  # fmt: skip
    parser.add_argument(
        "--rotate-duration-s", type=float, metavar="S",
        help="start a new file once the current one is S seconds old",
    )  # fmt: skip
    parser.add_argument(
        "--compression", choices=["zstd", "lz4", "none"], help="chunk compression (zstd)"
    )
    parser.add_argument(
        "--queue-capacity", type=int, metavar="N",
        help="samples buffered between reception and the writer; beyond, drops (16384)",
    )  # fmt: skip
    parser.add_argument(
        "--event-interval-s", type=float, metavar="S",
        help="minimum interval between rejection/drop events of one kind (1)",
    )  # fmt: skip
    add_service_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    settings, bus = parse_service_settings(parser, argv, RecorderSettings)
    return run_service(SERVICE, bus, lambda session, stop: Recorder(session, settings).serve(stop))
