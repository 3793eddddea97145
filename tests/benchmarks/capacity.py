"""How many devices one host serves at 100 Hz: ``orthosis up`` with every service (recorder
included) for a growing number of devices, each step measured from outside.

    uv run python -m tests.benchmarks.capacity [--steps 1 8 16 32 48 64 100] [--json PATH]

Per step the launcher starts afresh with N devices (``--source simulated``: the gateway's
scripted subjects; ``--source emulator``: the emulated orthoses on serial ports, closed
loop), and after a warm-up this process watches ``--seconds`` of it:

- every device's classifier motor commands: a tick is lost when its seq is missing;
- the age of each intent when it arrives here: its arrival minus the arrival of the
  gateway's sensor batch that completed its tick (what the pipeline adds; the pass rule).
  Also reported: its arrival minus its sensor time, minus the device's smallest
  (arrival − sensor time) of features, which adds what the gateway's own simulation delays
  the samples by (it generates every subject a block at a time, all in one thread);
- CPU of every process (``/proc``), the launcher with its embedded router included.

It watches the batches the services exchange (one sample per stream and round), not the
per-device keys, so that watching costs the services nothing they would not pay anyway.
After the window the launcher is stopped and the recording's own statistics (dropped,
missing by seq) are read. A step passes with no tick lost, every intent at most 20 ms old,
and a complete recording; the ramp stops after the first step that fails.

Baseline, same run: the same chain (assemble → standardise → infer → oracle → motor rule)
in one process, CPU per device-tick.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis.algorithm.methods import train
from orthosis.model.model_file import save_model
from orthosis.sim.simulated_subject import SimulatedSubject, calibration_recording
from orthosis.wire import keys
from orthosis.wire.messages import IntentMessage, MotorCommandMessage, decode
from orthosis.wire.tick_batches import decode_batch
from orthosis_services.bus import wait_for_presence
from orthosis_services.launcher.bus_access import MONITOR_CONFIG_NAME
from orthosis_services.launcher.service_plan import SERVICES
from orthosis_services.recordings.mcap_reader import read_mcap
from tests.benchmarks.pipeline_latency import in_process_baseline
from tests.benchmarks.replay_throughput import process_cpu_s
from tests.integration.conftest import free_port

MAX_INTENT_AGE_MS = 20.0
TICK_HZ = 100


@dataclass
class Watch:
    """What arrives here in the window, per device: stamps by seq."""

    features_offset_ns: dict[str, int] = field(default_factory=dict)  # min(arrival − sensor)
    # Arrival of the sensor batch holding each tick's tick-completing EMG sample, by device.
    sensors: dict[str, dict[int, int]] = field(default_factory=lambda: defaultdict(dict))
    intents: dict[str, list[tuple[int, int, int]]] = field(
        default_factory=lambda: defaultdict(list)
    )  # (seq, sensor time, arrival)
    commands: dict[str, set[int]] = field(default_factory=lambda: defaultdict(set))
    malformed: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_features(self, sample: zenoh.Sample) -> None:
        stamp = time.monotonic_ns()
        for item in self._items(sample):
            sensor_ns = _sensor_time(item.payload)
            with self.lock:
                offset = self.features_offset_ns.get(item.device)
                if offset is None or stamp - sensor_ns < offset:
                    self.features_offset_ns[item.device] = stamp - sensor_ns

    def on_sensors(self, sample: zenoh.Sample) -> None:
        stamp = time.monotonic_ns()
        for item in self._items(sample):
            if item.topic == "sensors/emg":
                sensor_ns = _sensor_time(item.payload)
                if sensor_ns % TICK_PERIOD_NS == 0:
                    with self.lock:
                        self.sensors[item.device][sensor_ns // TICK_PERIOD_NS] = stamp

    def on_intent(self, sample: zenoh.Sample) -> None:
        stamp = time.monotonic_ns()
        for item in self._items(sample):
            if item.topic == "intent":
                message = decode(IntentMessage, item.payload)
                with self.lock:
                    self.intents[item.device].append((message.seq, message.sensor_time_ns, stamp))

    def on_motor(self, sample: zenoh.Sample) -> None:
        for item in self._items(sample):
            if item.topic == "motor/command":
                command = decode(MotorCommandMessage, item.payload)
                if command.source == "classifier":
                    with self.lock:
                        self.commands[item.device].add(command.seq)

    def _items(self, sample: zenoh.Sample) -> list[Any]:
        try:
            return decode_batch(sample.payload.to_bytes())
        except Exception:
            self.malformed += 1
            return []


def _sensor_time(payload: bytes) -> int:
    start = payload.index(b'"sensor_time_ns":') + 17
    end = payload.index(b",", start)
    return int(payload[start:end])


def processes_cpu_s(pids: dict[str, int]) -> dict[str, float]:
    """CPU seconds of each named process still running."""
    cpu = {}
    for name, pid in pids.items():
        try:
            cpu[name] = process_cpu_s(pid)
        except OSError:  # gone (a service that died): left out, the step fails on its ticks
            continue
    return cpu


def launcher_pids(launcher: subprocess.Popen[bytes], state: Path) -> dict[str, int]:
    pids: dict[str, int] = json.loads((state / "logs/latest/pids.json").read_text())
    return {"launcher+router": launcher.pid, **pids}


def wait_up(stdout: Path, launcher: subprocess.Popen[bytes], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while "orthosis is up" not in stdout.read_text(errors="replace"):
        if launcher.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"orthosis up did not come up:\n{stdout.read_text()}")
        time.sleep(0.1)


def recording_stats(recordings: Path) -> dict[str, int]:
    """The recorder's final statistics (whole-session totals, in the last file it finished)."""
    totals: dict[str, int] = {}
    for path in sorted(recordings.glob("*.mcap")):
        stats = read_mcap(path).metadata_named("recorder_stats")
        for name in ("messages_written", "dropped_queue_full", "missing_by_seq", "rejected"):
            if name in stats:
                totals[name] = max(totals.get(name, 0), int(stats[name]))
    return totals


def run_step(devices: int, args: argparse.Namespace, model: Path, work: Path) -> dict[str, Any]:
    names = [f"c{index:03d}" for index in range(devices)]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    state = work / f"n{devices}"
    stdout = work / f"n{devices}.out"
    command = [
        sys.executable, "-m", "orthosis_services.cli.main", "up", "--listen", endpoint,
        "--state-dir", str(state), "--model", str(model), "--source", args.source,
        "--control-plane-port", str(free_port()), "--no-restart",
        *[argument for name in names for argument in ("--device", name)],
    ]  # fmt: skip
    clean = {k: v for k, v in os.environ.items() if not k.startswith("ORTHOSIS_")}
    with stdout.open("wb") as out:
        launcher = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=clean)
    watch = Watch()
    try:
        wait_up(stdout, launcher, timeout_s=120 + devices)
        # As a monitor would: the read-only credentials the launcher wrote.
        with zenoh.open(zenoh.Config.from_file(str(state / MONITOR_CONFIG_NAME))) as session:
            services = [s for s in SERVICES if s != "device_emulator" or args.source == "emulator"]
            wanted = [keys.alive(name, service) for name in names for service in services]
            wait_for_presence(session, wanted, timeout_s=60)
            time.sleep(args.warm_up_s)  # start-up transients out of the window
            pids = launcher_pids(launcher, state)
            subscribers = [
                session.declare_subscriber(keys.batches("sensors"), watch.on_sensors),
                session.declare_subscriber(keys.batches("features"), watch.on_features),
                session.declare_subscriber(keys.batches("intent"), watch.on_intent),
                session.declare_subscriber(keys.batches("motor"), watch.on_motor),
            ]
            time.sleep(0.5)
            with watch.lock:
                watch.intents.clear()
                watch.commands.clear()
            before, started = processes_cpu_s(pids), time.monotonic()
            time.sleep(args.seconds)
            after, elapsed = processes_cpu_s(pids), time.monotonic() - started
            for subscriber in subscribers:
                subscriber.undeclare()  # type: ignore[no-untyped-call]  # stub lacks "-> None"
            load = os.getloadavg()[0]
    finally:
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGTERM)
        try:
            launcher.wait(60)
        except subprocess.TimeoutExpired:
            launcher.kill()
            launcher.wait()
    recorded = recording_stats(state / "recordings")

    with watch.lock:
        ages_ms, source_ages_ms, lost, rates = [], [], 0, []
        for name in names:
            offset = watch.features_offset_ns.get(name)
            published = watch.sensors.get(name, {})
            for seq, sensor_ns, stamp in watch.intents.get(name, []):
                if seq in published:
                    ages_ms.append((stamp - published[seq]) / 1e6)
                if offset is not None:
                    source_ages_ms.append((stamp - sensor_ns - offset) / 1e6)
            seqs = sorted(watch.commands.get(name, set()))
            if len(seqs) < 2:
                lost += int(elapsed * TICK_HZ)
                rates.append(0.0)
                continue
            lost += seqs[-1] - seqs[0] + 1 - len(seqs)
            rates.append(len(seqs) / elapsed)
    per_process = {
        name: (after[name] - before[name]) * 1000 / (elapsed * TICK_HZ * devices)
        for name in after
        if name in before
    }
    cpu_ms = sum(per_process.values())
    p99_age = float(np.percentile(ages_ms, 99)) if ages_ms else float("inf")
    max_age = max(ages_ms) if ages_ms else float("inf")
    p99_source_age = float(np.percentile(source_ages_ms, 99)) if source_ages_ms else float("inf")
    recording_ok = recorded.get("dropped_queue_full", 1) == 0 and (
        recorded.get("missing_by_seq", 1) == 0
    )
    passed = lost == 0 and max_age <= MAX_INTENT_AGE_MS and min(rates) >= 0.99 * TICK_HZ
    return {
        "devices": devices,
        "passed": bool(passed and recording_ok),
        "ticks_lost": lost,
        "min_command_hz": round(min(rates), 1),
        "intent_age_p99_ms": round(p99_age, 2),
        "intent_age_max_ms": round(max_age, 2),
        "intent_age_from_sensor_time_p99_ms": round(p99_source_age, 2),
        "cpu_ms_per_device_tick": round(cpu_ms, 4),
        "per_process_cpu_ms": {name: round(value, 4) for name, value in per_process.items()},
        "recording": recorded,
        "load_average": round(load, 2),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, nargs="+", default=[1, 8, 16, 32, 48, 64, 100])
    parser.add_argument("--seconds", type=float, default=10.0, help="window per step")
    parser.add_argument("--warm-up-s", type=float, default=3.0)
    parser.add_argument("--source", choices=["simulated", "emulator"], default="simulated")
    parser.add_argument("--keep-going", action="store_true", help="do not stop at a failure")
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the figures here")
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="orthosis-capacity-"))
    calibration = calibration_recording(0, emg_kind="raw")
    model = train("dssm-partial", calibration, seed=0)
    save_model(model, work / "model.json")
    streams = SimulatedSubject(0).session(30.0, emg_kind="raw")
    baseline = in_process_baseline(model, streams)
    baseline_ms = float(np.median(baseline)) / 1000
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    print(f"baseline (one process, whole chain): {baseline_ms:.3f} ms CPU per device-tick")

    steps: list[dict[str, Any]] = []
    for devices in args.steps:
        step = run_step(devices, args, work / "model.json", work)
        steps.append(step)
        print(
            f"{devices:4d} devices: {'pass' if step['passed'] else 'FAIL'}  "
            f"lost {step['ticks_lost']}  min {step['min_command_hz']} Hz  "
            f"intent age p99 {step['intent_age_p99_ms']} ms max {step['intent_age_max_ms']} ms "
            f"(from sensor time p99 {step['intent_age_from_sensor_time_p99_ms']} ms)  "
            f"cpu {step['cpu_ms_per_device_tick']:.3f} ms/device-tick  "
            f"recording {step['recording']}  load {step['load_average']}"
        )
        print("      per process (ms/device-tick): " + ", ".join(
            f"{name} {value:.3f}" for name, value in step["per_process_cpu_ms"].items()
        ))  # fmt: skip
        if not step["passed"] and not args.keep_going:
            break
    passing = [step for step in steps if step["passed"]]
    best = max(passing, key=lambda step: step["devices"]) if passing else None
    figures = {
        "max_devices_no_loss": best["devices"] if best else 0,
        "cpu_ms_per_device_tick": best["cpu_ms_per_device_tick"] if best else None,
        "per_process_cpu_ms": best["per_process_cpu_ms"] if best else {},
        "baseline_cpu_ms_per_device_tick": round(baseline_ms, 4),
        "source": args.source,
        "seconds_per_step": args.seconds,
        "steps": steps,
    }
    print(f"max devices with no loss: {figures['max_devices_no_loss']}")
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
