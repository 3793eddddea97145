"""``orthosis replay FILE``: publish a recording's sensor and label topics back into a running
pipeline — at real time, at N× speed, as fast as possible, or in lockstep with the pipeline's
motor commands — optionally under other device ids and within a time range.

The replay is the gateway with recorded sources: the same publishers, seqs from 0 per topic,
the recorded sensor times, and the gateway's pacers, so a replay is indistinguishable from a
session streamed by the gateway (and the live = offline test covers both).

A truncated or corrupt file is refused (exit code 1, naming the file, the byte where the
damage starts and the repair command); messages recorded twice or out of sensor-time order
are named on stderr and replayed once each, in sensor-time order.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
from pathlib import Path

from orthosis.errors import InvalidInputError
from orthosis.wire import keys
from orthosis_services.bus import (
    add_bus_arguments,
    bus_settings_from_args,
    configure_logging,
    run_service,
)
from orthosis_services.gateway.service import Gateway
from orthosis_services.gateway.settings import GatewaySettings
from orthosis_services.recordings.errors import RecordingsError
from orthosis_services.recordings.mcap_reader import read_mcap
from orthosis_services.recordings.mcap_recording import (
    REPLAYED_TOPICS,
    choose_device,
    sensor_track,
)
from orthosis_services.replay.mcap_source import (
    RecordedSource,
    recorded_out_of_order,
    without_duplicates,
)
from orthosis_services.replay.progress import ReplayProgress

logger = logging.getLogger(__name__)

PROG = "orthosis replay"
SERVICE = "replay"
DEFAULT_LOCKSTEP_WINDOW = 8
# Whom a lockstep replay trades with directly: its readings go to the standardiser, the
# motor commands it paces itself by come from the motor bridge.
LOCKSTEP_PARTNERS = ("standardiser", "motor_bridge")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, metavar="FILE", help="an orthosis MCAP recording")
    parser.add_argument(
        "--device", dest="devices", action="append", metavar="ID",
        help="recorded device to replay, repeatable (default: every device with sensor data)",
    )  # fmt: skip
    parser.add_argument(
        "--map", dest="mapping", action="append", default=[], metavar="OLD=NEW",
        help="publish device OLD as device NEW (replay beside the live device), repeatable",
    )  # fmt: skip
    pacing = parser.add_argument_group("pacing")
    pacing.add_argument(
        "--pacing", choices=["realtime", "asap", "lockstep"], default="realtime",
        help="realtime (times --speed), asap, or lockstep with the pipeline (realtime)",
    )  # fmt: skip
    pacing.add_argument("--speed", type=float, default=1.0, help="realtime: speed factor (1)")
    pacing.add_argument(
        "--lockstep-window", type=int, default=DEFAULT_LOCKSTEP_WINDOW, metavar="TICKS",
        help=f"lockstep: ticks in flight without a motor command ({DEFAULT_LOCKSTEP_WINDOW})",
    )  # fmt: skip
    pacing.add_argument(
        "--lockstep-timeout-s", type=float, default=10.0, metavar="S",
        help="lockstep: give up when no motor command comes for this long (10)",
    )  # fmt: skip
    window = parser.add_argument_group("time range (seconds after the recording's start)")
    window.add_argument("--start", type=float, default=0.0, metavar="S", help="from (0)")
    window.add_argument("--end", type=float, default=None, metavar="S", help="until (the end)")
    parser.add_argument(
        "--wait-for", action="append", default=[], metavar="SERVICE",
        help="start once these services are present and reachable for every replayed device, "
        "repeatable (lockstep default: " + " and ".join(LOCKSTEP_PARTNERS) + ")",
    )  # fmt: skip
    parser.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=None,
        help="progress bar on stderr (default: when stderr is a terminal)",
    )  # fmt: skip
    parser.add_argument(
        "--log-level", choices=["DEBUG", "INFO", "WARNING", "ERROR"], default="WARNING"
    )
    add_bus_arguments(parser)


def parse_mapping(pairs: list[str]) -> dict[str, str]:
    mapping: dict[str, str] = {}
    for pair in pairs:
        old, equals, new = pair.partition("=")
        if not equals:
            raise InvalidInputError(f"--map {pair!r}: expected OLD=NEW")
        if old in mapping:
            raise InvalidInputError(f"--map names device {old!r} twice")
        mapping[keys.check_device_id(old)] = keys.check_device_id(new)
    return mapping


def recorded_sources(args: argparse.Namespace) -> dict[str, RecordedSource]:
    """Target device id → its recorded source; every problem is a ``RecordingsError`` or an
    ``InvalidInputError`` naming it."""
    if args.end is not None and args.end <= args.start:
        raise InvalidInputError(f"--end {args.end} must be after --start {args.start}")
    contents = read_mcap(args.file)
    recorded = sorted({m.device for m in contents.messages if m.topic in REPLAYED_TOPICS})
    chosen = [choose_device(contents, d) for d in (args.devices or recorded)]
    if not chosen:
        raise RecordingsError(f"{args.file} holds no sensor or label messages to replay")
    mapping = parse_mapping(args.mapping)
    unknown = sorted(set(mapping) - set(chosen))
    if unknown:
        raise InvalidInputError(f"--map names devices {unknown} that are not replayed {chosen}")
    sources: dict[str, RecordedSource] = {}
    for device in chosen:
        target = mapping.get(device, device)
        if target in sources:
            raise InvalidInputError(f"two replayed devices would both be published as {target!r}")
        track, copies = without_duplicates(sensor_track(contents, device), str(args.file))
        for note in [*recorded_out_of_order(contents, device), *copies]:
            warn(note)
        source = RecordedSource(
            track, name=args.file.name, start_s=args.start, end_s=args.end
        )  # fmt: skip
        if source.total_emg == 0:
            raise RecordingsError(
                f"{args.file}: device {device!r} has no EMG in the chosen time range"
            )
        sources[target] = source
    return sources


def wait_for(args: argparse.Namespace) -> list[str]:
    """The services to await: as given, or in lockstep the two it trades with directly (a
    tick sent before they are reachable is lost, and lockstep would wait for it forever)."""
    if args.wait_for or args.pacing != "lockstep":
        return list(args.wait_for)
    return list(LOCKSTEP_PARTNERS)


def warn(text: str) -> None:
    """What the replay found wrong in a recording it still replays, on stderr."""
    print(f"{PROG}: warning: {text}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    try:
        sources = recorded_sources(args)
        settings = GatewaySettings(
            devices=list(sources), source="simulated", recordings=[], ports=[],
            pacing=args.pacing, speed=args.speed, lockstep_timeout_s=args.lockstep_timeout_s,
            lockstep_window=args.lockstep_window, wait_for=wait_for(args), linger=False,
        )  # fmt: skip
        bus = bus_settings_from_args(args)
    except (InvalidInputError, ValueError) as error:  # RecordingsError is an InvalidInputError
        print(f"{PROG}: {error}", file=sys.stderr)
        return 1 if isinstance(error, RecordingsError) else 2
    show = sys.stderr.isatty() if args.progress is None else args.progress
    progress = ReplayProgress(sources) if show else contextlib.nullcontext()
    with progress:
        return run_service(
            SERVICE, bus, lambda session, stop: Gateway(session, settings, sources).serve(stop)
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))
