"""End-to-end latency of the live pipeline: a sensor sample's publication → the motor command
it causes, at 100 Hz, with standardiser, inference, oracle, motor bridge and recorder as
separate processes; and the same chain in one process as the baseline, in the same run.

    uv run python -m tests.benchmarks.pipeline_latency [--seconds 30]

This process is the sensor gateway: it publishes a simulated subject's raw 200 Hz EMG (so
every 10 ms tick is completed by one EMG sample) plus motor, IMU and pressure samples in
real time, and timestamps each tick-completing EMG sample just before ``put``. It also
subscribes to features, learners, intent and motor command and timestamps arrivals, so each
stage is measured on one monotonic clock. Arrival stamps include this process's own
subscriber hop, the same for every stage.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis.algorithm.methods import train
from orthosis.algorithm.streaming import InferenceState, OracleState
from orthosis.features.feature_assembler import FeatureAssembler
from orthosis.features.feature_stage import FeatureSpec, SampleStream
from orthosis.intents import INITIAL_MOTOR_COMMAND, next_motor_command
from orthosis.model.model_file import Model, save_model
from orthosis.sim.simulated_subject import SimulatedStreams, SimulatedSubject, calibration_recording
from orthosis.wire import keys
from orthosis.wire.keys import Modality
from orthosis.wire.messages import (
    EmgSample,
    JointAngleSample,
    MotorPositionSample,
    PressureSample,
    SensorMessage,
    encode,
)
from orthosis.wire.tick_batches import STREAM_OF_TOPIC, BatchItem, decode_batch, encode_batch
from orthosis_services.bus import BusSettings, make_zenoh_config, wait_for_presence
from orthosis_services.recordings.mcap_recording import push_held_sample
from tests.benchmarks.service_group import service_group
from tests.integration.conftest import free_port

DEVICE = "bench1"
STAGES = ("features", "learners", "intent", "motor/command")
WARM_UP_TICKS = 200


def percentile_line(name: str, micros: list[float]) -> str:
    p50, p99 = np.percentile(micros, [50, 99])
    return (
        f"{name:28s} p50 {p50 / 1000:6.3f} ms  p99 {p99 / 1000:6.3f} ms  "
        f"max {max(micros) / 1000:7.3f} ms  (n={len(micros)})"
    )


Published = tuple[int, str, SensorMessage, bool]


def sensor_messages(streams: SimulatedStreams) -> list[Published]:
    """(sensor time, key, message, completes a tick) in publication order: time order, the
    other modalities before EMG at equal times, as a gateway publishes them."""
    ranked: list[tuple[int, int, str, SensorMessage]] = []
    scalars: list[tuple[SampleStream, Modality, Callable[[int, int, float], SensorMessage]]] = [
        (streams.motor, Modality.MOTOR, lambda s, t, v: MotorPositionSample(
            device=DEVICE, seq=s, sensor_time_ns=t, motor_position_counts=v)),
        (streams.joint_angle, Modality.IMU, lambda s, t, v: JointAngleSample(
            device=DEVICE, seq=s, sensor_time_ns=t, joint_angle_rad=v)),
        (streams.pressure, Modality.PRESSURE, lambda s, t, v: PressureSample(
            device=DEVICE, seq=s, sensor_time_ns=t, pressure_n=v)),
    ]  # fmt: skip
    for stream, modality, build in scalars:
        key = keys.sensor(DEVICE, modality)
        for seq, (t, v) in enumerate(
            zip(np.asarray(stream.times_ns), np.asarray(stream.values), strict=True)
        ):
            ranked.append((int(t), 0, key, build(seq, int(t), float(v))))
    emg_key = keys.sensor(DEVICE, Modality.EMG)
    emg_values = np.asarray(streams.emg.values)
    for seq, t in enumerate(np.asarray(streams.emg.times_ns)):
        frame = [float(x) for x in emg_values[seq]]
        message = EmgSample(device=DEVICE, seq=seq, sensor_time_ns=int(t), kind="raw", emg=frame)
        ranked.append((int(t), 1, emg_key, message))
    ranked.sort(key=lambda item: (item[0], item[1]))
    return [(t, key, m, rank == 1 and t % TICK_PERIOD_NS == 0) for t, rank, key, m in ranked]


def in_process_baseline(model: Model, streams: SimulatedStreams) -> list[float]:
    """The same chain in one process: assemble → standardise → infer → oracle → command."""
    spec = FeatureSpec(emg_kind="raw", motor=True, joint_angle=True, pressure=True)
    assembler = FeatureAssembler(spec)
    config = model.document.algorithm
    inference = InferenceState(model.ensemble, config)
    oracle = OracleState(model.ensemble.size)
    command = INITIAL_MOTOR_COMMAND
    latencies = []
    for _, _, message, _ in sensor_messages(streams):
        started = time.perf_counter_ns()
        if isinstance(message, EmgSample):
            ticks = assembler.push_emg(message.sensor_time_ns, np.array(message.emg))
            for tick in ticks:
                x = model.standardiser.transform(tick.features)
                out = inference.step(x, config)
                updated = oracle.observe(
                    inference.ensemble, x, out.filtered, out.entropies, config.oracle
                )
                if updated is not None:
                    inference.adopt(updated)
                command = next_motor_command(out.intent, command)
            if ticks:
                latencies.append((time.perf_counter_ns() - started) / 1000)
        else:
            push_held_sample(assembler, message)
    return latencies[WARM_UP_TICKS:]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--mode",
        choices=["client", "peer"],
        default="client",
        help="Zenoh mode of the services: clients route every sample through the router; "
        "peers learn each other from it (gossip) and connect directly",
    )
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the figures here")
    args = parser.parse_args()

    calibration = calibration_recording(args.seed, emg_kind="raw")
    model = train("dssm-partial", calibration, seed=args.seed)
    streams = SimulatedSubject(args.seed).session(args.seconds, emg_kind="raw")
    messages = sensor_messages(streams)
    baseline = in_process_baseline(model, streams)

    state = Path(tempfile.mkdtemp(prefix="orthosis-latency-"))
    save_model(model, state / "model.json")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(
        make_zenoh_config(BusSettings(mode="router", listen=[endpoint], connect=[]))
    )
    common = ["--connect", endpoint, "--device", DEVICE, "--mode", args.mode]
    if args.mode == "peer":
        common += ["--listen", "tcp/127.0.0.1:0"]
    model_flag = ["--model", str(state / "model.json")]
    children = {
        "standardiser": model_flag, "inference": model_flag, "oracle": model_flag,
        "motor_bridge": ["--model-version", "0"], "recorder": ["--directory", str(state)],
    }  # fmt: skip
    group = service_group(children, common, state)
    arrivals: dict[str, dict[int, int]] = {stage: {} for stage in STAGES}
    published: dict[int, int] = {}
    try:
        group.start()
        with zenoh.open(
            make_zenoh_config(BusSettings(mode="client", connect=[endpoint]))
        ) as session:
            wait_for_presence(
                session, [keys.alive(DEVICE, name) for name in children], timeout_s=60
            )
            # The batches the services exchange, as each next stage receives them (the
            # per-device copies travel below them, for monitors).
            subscribers = []
            for stream in sorted({STREAM_OF_TOPIC[stage] for stage in STAGES}):

                def on_sample(sample: zenoh.Sample) -> None:
                    stamp = time.monotonic_ns()
                    for item in decode_batch(sample.payload.to_bytes()):
                        table = arrivals.get(item.topic)
                        if table is None or item.device != DEVICE:
                            continue
                        # Only the seq is needed: find it without a full parse.
                        start = item.payload.index(b'"seq":') + 6
                        end = item.payload.index(b",", start)
                        table.setdefault(int(item.payload[start:end]), stamp)

                subscribers.append(session.declare_subscriber(keys.batches(stream), on_sample))
            # As the gateway sends them: a tick's samples in one batch, sent when its last
            # (the tick-completing EMG sample) is due.
            publisher = session.declare_publisher(
                keys.batch("sensors", "benchmark"),
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA_HIGH,
            )
            pending: list[BatchItem] = []
            time.sleep(
                0.5
            )  # let the declarations propagate before the first tick (not a sync point)
            start_wall = time.monotonic_ns()
            for sensor_time, key, message, completes in messages:
                due = start_wall + sensor_time
                while (wait := due - time.monotonic_ns()) > 200_000:
                    time.sleep(wait / 1e9 - 0.0002)
                while time.monotonic_ns() < due:
                    pass
                pending.append(BatchItem(DEVICE, key.split("/", 2)[2], encode(message)))
                if completes:
                    published[sensor_time // 10_000_000] = time.monotonic_ns()
                    publisher.put(encode_batch(pending))
                    pending.clear()
            deadline = time.monotonic() + 5
            while (
                len(arrivals["motor/command"]) < len(published) * 0.99
                and time.monotonic() < deadline
            ):
                time.sleep(0.05)
            for subscriber in subscribers:
                subscriber.undeclare()  # type: ignore[no-untyped-call]  # stub lacks "-> None"
            publisher.undeclare()  # type: ignore[no-untyped-call]
    finally:
        codes = group.stop(10.0)
        router.close()  # type: ignore[no-untyped-call]
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}; {args.seconds:.0f} s at 100 Hz, first {WARM_UP_TICKS} "
        f"ticks dropped; services in {args.mode} mode; exit codes {codes}"
    )
    ticks = sorted(t for t in published if t >= WARM_UP_TICKS)
    previous: dict[int, int] = published
    for stage in STAGES:
        table = arrivals[stage]
        hop = [(table[t] - previous[t]) / 1000 for t in ticks if t in table and t in previous]
        total = [(table[t] - published[t]) / 1000 for t in ticks if t in table]
        print(percentile_line(f"sensor → {stage}", total))
        if stage != "features":
            print(percentile_line(f"  stage hop → {stage}", hop))
        previous = table
    commands = arrivals["motor/command"]
    end_to_end = [(commands[t] - published[t]) / 1000 for t in ticks if t in commands]
    print(f"motor commands missing for {len(ticks) - len(end_to_end)} of {len(ticks)} ticks")
    print(percentile_line("one process (baseline)", baseline))
    ratio = statistics.median(end_to_end) / statistics.median(baseline)
    print(f"ratio of p50s, processes / one process: {ratio:.1f}x")
    if args.json is not None:
        p50, p99 = np.percentile(end_to_end, [50, 99])
        figures = {
            "p50_ms": round(float(p50) / 1000, 3),
            "p99_ms": round(float(p99) / 1000, 3),
            "max_ms": round(max(end_to_end) / 1000, 3),
            "baseline_p50_ms": round(statistics.median(baseline) / 1000, 3),
            "missing_commands": len(ticks) - len(end_to_end),
            "ticks": len(ticks),
            "mode": args.mode,
            "load_average": round(os.getloadavg()[0], 2),
        }
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
