"""What a machine of the test clinic does and sees, run inside its namespace by
``tests.deployment.clinic``; each command prints one JSON object on stdout.

    connect CONFIG                 can a client with this config connect?
    ready CONFIG DEVICE SERVICES   wait (60 s) for the services' liveliness tokens
    flood CONFIG HOST PORT         connection attempts on the router: raw TCP with garbage,
                                   then Zenoh clients with this (refused) config
    watch CONFIG DEVICE SECONDS    rates of every stage, latency sensor → motor command
    forge CONFIG DEVICE            a monitor writes what the pipeline acts on; a second
                                   monitor session says what got through
    commands CONFIG DEVICE SECONDS every motor command's arrival (wall clock) and source
    threshold URL CA TOKEN DEVICE  a therapist's HTTPS threshold change, until applied
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import sys
import threading
import time
from collections import defaultdict
from typing import Any

import httpx
import zenoh

from orthosis.wire import keys
from orthosis_services.bus import PresenceTimeoutError, wait_for_presence
from tests.message_builders import forged_writes

TICK_NS = 10_000_000
FLOOD_CONNECTIONS = 100
FLOOD_CLIENTS = 30
STAGES = {
    "emg": lambda device: keys.sensor(device, keys.Modality.EMG),
    "sensors": keys.sensors,  # every modality: the tick's last reading starts its latency
    "features": keys.features,
    "learners": keys.learners,
    "intent": keys.intent,
    "oracle": keys.oracle_status,
    "command": keys.motor_command,
}


def open_session(config_path: str) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_file(config_path))


def connect(args: argparse.Namespace) -> dict[str, Any]:
    try:
        with open_session(args.config):
            return {"connected": True}
    except zenoh.ZError as error:
        return {"connected": False, "error": str(error)[:200]}


def flood(args: argparse.Namespace) -> dict[str, Any]:
    started = time.monotonic()
    garbage = 0
    for index in range(FLOOD_CONNECTIONS):
        try:
            with socket.create_connection((args.host, int(args.port)), timeout=5) as link:
                link.sendall(bytes([index % 256]) * 512)
                garbage += 1
        except OSError:
            pass  # the router may reset a connection that sends garbage: that is the point
    refused = sum(1 for _ in range(FLOOD_CLIENTS) if not connect(args)["connected"])
    return {
        "garbage_connections": garbage,
        "refused_clients": refused,
        "clients": FLOOD_CLIENTS,
        "seconds": time.monotonic() - started,
    }


def ready(args: argparse.Namespace) -> dict[str, Any]:
    wanted = [keys.alive(args.device, name) for name in args.services.split(",")]
    with open_session(args.config) as session:
        try:
            wait_for_presence(session, wanted, timeout_s=60.0)
        except PresenceTimeoutError as error:
            return {"ready": False, "error": str(error)}
    return {"ready": True}


def watch(args: argparse.Namespace) -> dict[str, Any]:
    arrivals: dict[str, list[tuple[float, dict[str, Any]]]] = defaultdict(list)
    lock = threading.Lock()

    def receiver(stage: str) -> Any:
        def receive(sample: zenoh.Sample) -> None:
            now = time.monotonic()
            message = json.loads(sample.payload.to_bytes())
            with lock:
                arrivals[stage].append((now, message))

        return receive

    with open_session(args.config) as session:
        subscribers = [
            session.declare_subscriber(key_of(args.device), receiver(stage))
            for stage, key_of in STAGES.items()
        ]
        time.sleep(args.seconds)
        for subscriber in subscribers:
            subscriber.undeclare()  # type: ignore[no-untyped-call]
    with lock:
        seen = {stage: list(values) for stage, values in arrivals.items()}
    rates = {}
    for stage in STAGES.keys() - {"sensors"}:
        values = seen.get(stage, [])
        span = values[-1][0] - values[0][0] if len(values) > 1 else 0.0
        rates[stage] = (len(values) - 1) / span if span > 0 else 0.0
    # Sensor → motor: a command's arrival minus the arrival of the last sensor reading of its
    # tick (the reading that completed it), both seen here through the same router: the
    # hops to this monitor cancel out to within the reading's own path.
    completed: dict[int, float] = {}  # tick (its sensor time, 10 ms slots) → last arrival
    for arrived, message in seen.get("sensors", []):
        tick = -(-message["sensor_time_ns"] // TICK_NS)  # the tick a reading belongs to
        completed[tick] = max(completed.get(tick, arrived), arrived)
    latencies = []
    for arrived, message in seen.get("command", []):
        tick = -(-message["sensor_time_ns"] // TICK_NS)
        if message["source"] == "classifier" and tick in completed:
            latencies.append((arrived - completed[tick]) * 1e3)
    return {
        "hz": rates,
        "end_to_end_ms": sorted(latencies),
        "end_to_end_p50_ms": statistics.median(latencies) if latencies else None,
        "end_to_end_p99_ms": statistics.quantiles(latencies, n=100)[98]
        if len(latencies) >= 2
        else None,
    }


def forge(args: argparse.Namespace) -> dict[str, Any]:
    device = args.device
    forged = forged_writes(device)
    seen: list[tuple[str, bytes]] = []
    sources: set[str] = set()

    def witness_sample(sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        seen.append((key, payload))
        if key == keys.motor_command(device):
            source = json.loads(payload).get("source")
            if source is not None:
                sources.add(source)

    with open_session(args.config) as writer, open_session(args.config) as witness:
        subscribers = [
            witness.declare_subscriber(key_expr, witness_sample)
            for key_expr in (keys.everything(device), keys.batches("intent"))
        ]
        time.sleep(0.5)
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            for key, payload in forged.items():
                writer.put(key, payload)
            time.sleep(0.01)
        time.sleep(0.3)
        for subscriber in subscribers:
            subscriber.undeclare()  # type: ignore[no-untyped-call]
    through = sorted({key for key, payload in list(seen) if forged.get(key) == payload})
    return {"let_through": through, "witnessed": len(seen), "command_sources": sorted(sources)}


def commands(args: argparse.Namespace) -> dict[str, Any]:
    received: list[tuple[float, str]] = []

    def receive(sample: zenoh.Sample) -> None:
        received.append((time.time(), json.loads(sample.payload.to_bytes())["source"]))

    with open_session(args.config) as session:
        subscriber = session.declare_subscriber(keys.motor_command(args.device), receive)
        print(json.dumps({"ready": True}), flush=True)
        time.sleep(args.seconds)
        subscriber.undeclare()  # type: ignore[no-untyped-call]
    return {"commands": list(received)}


def threshold(args: argparse.Namespace) -> dict[str, Any]:
    headers = {"Authorization": f"Bearer {args.token}"}
    with httpx.Client(verify=args.ca, headers=headers, timeout=20.0) as client:
        url = f"{args.url}/api/devices/{args.device}"
        before = client.get(f"{url}/config").json()
        changed = client.put(f"{url}/thresholds", json={"relax": 0.5, "open": 0.6, "close": 0.55})
        after = client.get(f"{url}/config").json()
        refused_plain = _plain_http_refused(args.url)
    return {
        "status": changed.status_code,
        "answer": changed.json(),
        "before": before,
        "after": after,
        "plain_http_refused": refused_plain,
    }


def _plain_http_refused(url: str) -> bool:
    try:
        httpx.get(url.replace("https://", "http://"), timeout=5.0)
    except httpx.HTTPError:
        return True
    return False


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.deployment.probe")
    commands_of = parser.add_subparsers(dest="command", required=True)
    for name in ("connect", "watch", "forge", "commands"):
        sub = commands_of.add_parser(name)
        sub.add_argument("config")
        if name != "connect":
            sub.add_argument("device")
        if name in ("watch", "commands"):
            sub.add_argument("seconds", type=float)
    sub = commands_of.add_parser("ready")
    for name in ("config", "device", "services"):
        sub.add_argument(name)
    sub = commands_of.add_parser("flood")
    for name in ("config", "host", "port"):
        sub.add_argument(name)
    sub = commands_of.add_parser("threshold")
    for name in ("url", "ca", "token", "device"):
        sub.add_argument(name)
    args = parser.parse_args(argv)
    run = {
        "connect": connect, "watch": watch, "forge": forge, "commands": commands,
        "threshold": threshold, "ready": ready, "flood": flood,
    }[args.command]  # fmt: skip
    print(json.dumps(run(args)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
