"""Lockstep replay throughput: a recording replayed by ``orthosis replay --pacing lockstep``
through standardiser, inference (``--lockstep``), oracle and motor bridge as separate
processes, from the replay's start to the motor command of the last tick, in multiples of
real time — for each lockstep window asked for, with window 1 (the strict handshake) as the
in-run baseline, and the offline batch engine on the same recording for scale.

    uv run python -m tests.benchmarks.replay_throughput [--seconds 120] [--windows 1 8]

Needs ``../shared/data`` (the lab session jx_00, imported into MCAP in a temporary folder).
Every run starts fresh services (the oracle adapts the model during a run) and checks that
all ticks got their classifier command and that they equal the offline commands.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from orthosis.model.model_file import save_model
from orthosis.studies.evaluation import run_model
from orthosis.wire import keys
from orthosis.wire.messages import MotorCommandMessage, decode
from orthosis.wire.tick_batches import decode_batch
from orthosis_services.bus import BusSettings, make_zenoh_config, wait_for_presence
from orthosis_services.recordings.dataset_import import import_source
from orthosis_services.recordings.mcap_recording import load_mcap_recording
from tests.benchmarks.service_group import service_group
from tests.integration.conftest import free_port
from tests.real_data import LAB, adaptive_lab_model

DEVICE = "lab1"
WATCHDOG_MS = 1000


class LastCommand:
    """Classifier commands of one device by seq; ``done`` is set at the last tick's."""

    def __init__(self, session: zenoh.Session, device: str, last_tick: int) -> None:
        self.commands: dict[int, int] = {}
        self.first_s: float | None = None  # monotonic arrival of the first command
        self.last_s = 0.0
        self.done = threading.Event()
        self._last_tick = last_tick
        self._device = device
        # The batches the services exchange (the per-device copies are for monitors).
        self._subscriber = session.declare_subscriber(keys.batches("motor"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        for item in decode_batch(sample.payload.to_bytes()):
            if item.device == self._device and item.topic == "motor/command":
                self._take(decode(MotorCommandMessage, item.payload))

    def _take(self, message: MotorCommandMessage) -> None:
        if message.source == "classifier":
            now = time.monotonic()
            if self.first_s is None:
                self.first_s = now
            self.commands.setdefault(message.seq, int(message.command))
            if message.seq >= self._last_tick and not self.done.is_set():
                self.last_s = now
                self.done.set()

    def close(self) -> None:
        self._subscriber.undeclare()  # type: ignore[no-untyped-call]  # stub lacks "-> None"


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a running process (Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_once(
    state: Path,
    recording: Path,
    model: Path,
    window: int,
    ticks: int,
    mode: str,
    run: int,
    profile: Path | None = None,
) -> tuple[float, float, dict[int, int], dict[str, float]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(
        make_zenoh_config(BusSettings(mode="router", listen=[endpoint], connect=[]))
    )
    device = f"bench{run}"
    common = ["--connect", endpoint, "--mode", mode]
    if mode == "peer":
        common += ["--listen", "tcp/127.0.0.1:0"]
    service_args = [*common, "--device", device]
    model_flag = ["--model", str(model)]
    children = {
        "standardiser": model_flag, "inference": [*model_flag, "--lockstep"],
        "oracle": model_flag,
        # A replay's intents lag its features by up to the window, and a starved process can
        # stall for longer than the live 100 ms: a watchdog that only guards against a hang.
        "motor_bridge": ["--model-version", "0", "--watchdog-timeout-ms", str(WATCHDOG_MS)],
    }  # fmt: skip
    group = service_group(children, service_args, state, f"-{run}")
    try:
        group.start()
        with zenoh.open(make_zenoh_config(BusSettings(mode="client", connect=[endpoint]))) as s:
            wait_for_presence(s, [keys.alive(device, name) for name in children], timeout_s=60)
            listener = LastCommand(s, device, ticks - 1)
            pids = group.pids()
            cpu_before = {name: process_cpu_s(pid) for name, pid in pids.items()}
            replay_before = _children_cpu_s()
            started = time.monotonic()
            replay = subprocess.run(
                [
                    sys.executable,
                    *([] if profile is None else ["-m", "cProfile", "-o", f"{profile}.{window}"]),
                    "-m", "orthosis_services.replay", str(recording),
                    "--map", f"{DEVICE}={device}", "--pacing", "lockstep",
                    "--lockstep-window", str(window), "--no-progress", *common,
                ],
                capture_output=True, text=True, timeout=1800, check=False,
            )  # fmt: skip
            if replay.returncode != 0:
                raise RuntimeError(f"replay failed: {replay.stderr}")
            if not listener.done.wait(60):
                raise RuntimeError("the last tick's motor command never came")
            elapsed = time.monotonic() - started
            cpu = {name: process_cpu_s(pid) - cpu_before[name] for name, pid in pids.items()}
            cpu["replay (incl. start-up)"] = _children_cpu_s() - replay_before
            listener.close()
    finally:
        codes = group.stop(10.0)
        router.close()  # type: ignore[no-untyped-call]
    if set(codes.values()) != {0}:
        raise RuntimeError(f"a service exited badly: {codes}")
    assert listener.first_s is not None
    steady = listener.last_s - listener.first_s  # first to last command: start-up excluded
    return elapsed, steady, listener.commands, cpu


def _children_cpu_s() -> float:
    """User + system CPU of every child process waited for so far (services and replay)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=120.0, help="recording length (120)")
    parser.add_argument("--windows", type=int, nargs="+", default=[1, 8, 32])
    parser.add_argument("--mode", choices=["peer", "client"], default="peer")
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the figures here")
    parser.add_argument(
        "--profile-replay", type=Path, metavar="PREFIX",
        help="run the replay under cProfile, writing PREFIX.<window>",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if not (LAB / "jx_00.csv").is_file():
        print(f"real data not present: {LAB}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="replay-bench-") as folder:
        state = Path(folder)
        model = adaptive_lab_model()
        save_model(model, state / "model.json")
        recording = import_source(
            f"{LAB / 'jx_00.csv'}#seconds=0-{args.seconds:g}", state / "jx_00.mcap", device=DEVICE
        ).path
        offline_recording = load_mcap_recording(recording)
        ticks = offline_recording.n_ticks
        started = time.perf_counter()
        offline = run_model(model, offline_recording)
        offline_s = time.perf_counter() - started
        duration_s = ticks / 100.0
        load = os.getloadavg()
        print(
            f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
            f"{platform.python_version()}; load average before {load[0]:.2f}; services as "
            f"{args.mode}s; {ticks} ticks ({duration_s:.0f} s) of jx_00, "
            f"{offline.oracle_updates} oracle updates"
        )
        print(
            f"offline batch engine (one process): {offline_s:.2f} s = "
            f"{duration_s / offline_s:.0f}x real time"
        )
        results: dict[int, float] = {}
        runs: list[dict[str, object]] = []
        for run, window in enumerate(args.windows):
            elapsed, steady, commands, cpu = run_once(
                state, recording, state / "model.json", window, ticks, args.mode, run,
                args.profile_replay,
            )  # fmt: skip
            live = np.array([commands.get(t, -1) for t in range(ticks)], dtype=np.int8)
            missing = int(np.sum(live == -1))
            differ = int(np.sum((live != -1) & (live != offline.commands)))
            results[window] = steady
            print(
                f"lockstep window {window:3d}: first to last command {steady:6.2f} s = "
                f"{(ticks - 1) / steady:5.0f} ticks/s = {duration_s / steady:5.1f}x real time; "
                f"with the replay's start-up {elapsed:6.2f} s = {duration_s / elapsed:5.1f}x; "
                f"ticks without a classifier command "
                f"{missing}, differing from offline {differ}; load average now "
                f"{os.getloadavg()[0]:.2f}"
            )
            runs.append({
                "window": window, "realtime_factor": round(duration_s / steady, 2),
                "realtime_factor_with_start_up": round(duration_s / elapsed, 2),
                "missing": missing, "differing": differ,
                "equal_to_offline": missing == 0 and differ == 0,
                "cpu_ms_per_tick": {name: round(s / ticks * 1e3, 3) for name, s in cpu.items()},
            })  # fmt: skip
            shares = ", ".join(f"{name} {s / ticks * 1e3:.2f}" for name, s in cpu.items())
            print(f"    CPU ms per tick during the replay: {shares}")
        baseline = results.get(1)
        if baseline is not None:
            for window, elapsed in results.items():
                print(f"steady throughput, window {window} / window 1: {baseline / elapsed:.2f}x")
        if args.json is not None:
            best = max(runs, key=lambda run: float(str(run["realtime_factor"])))
            figures = {
                "realtime_factor": best["realtime_factor"],
                "equal_to_offline": all(run["equal_to_offline"] for run in runs),
                "window": best["window"],
                "offline_realtime_factor": round(duration_s / offline_s, 1),
                "ticks": ticks,
                "runs": runs,
            }
            args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
