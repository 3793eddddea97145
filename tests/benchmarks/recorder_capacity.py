"""How many devices at 100 Hz one recorder process sustains: this process publishes, for N
devices at once, the traffic of a live session (per 10 ms tick: EMG, label, features,
learners, intent, oracle status, motor command, motor state) for some seconds, in one batch
per stream and tick as the services send them; the recorder records all of it; its file says
how many messages it wrote, dropped (queue full) and saw missing by seq. N doubles until the
recorder loses messages. Baseline, same run: the recorder's own write path (validate +
append) in this process, messages per second.

    uv run python -m tests.benchmarks.recorder_capacity [--seconds 10] [--max-devices 32]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh

from orthosis.intents import Intent, MotorCommand
from orthosis.wire import keys
from orthosis.wire.messages import (
    EmgSample,
    FeatureVector,
    IntentMessage,
    LabelSample,
    LearnerOutputs,
    Message,
    MotorCommandMessage,
    MotorState,
    OracleStatus,
    decode,
    encode,
)
from orthosis.wire.tick_batches import STREAM_OF_TOPIC, STREAMS, BatchItem, encode_batch
from orthosis.wire.topic_schemas import schema_of_topic
from orthosis_services.bus import BusSettings, make_zenoh_config, wait_for_presence
from orthosis_services.recorder.recording_file import RecordingFile, create_output
from orthosis_services.recordings.mcap_reader import read_mcap
from tests.integration.conftest import free_port

TICK_S = 0.01
LEARNERS = 10  # the ensemble size of the paper's DSSM


def tick_messages(device: str, seq: int) -> list[tuple[str, Message]]:
    """One tick of one device as the pipeline publishes it."""
    t = seq * 10_000_000
    common = {"device": device, "seq": seq, "sensor_time_ns": t}
    features = [0.1 * (seq % 7)] * 9
    return [
        (keys.sensor(device, keys.Modality.EMG),
         EmgSample(**common, kind="envelope", emg=[float(seq % 50)] * 8)),
        (keys.label(device), LabelSample(**common, intent=Intent(seq // 300 % 3))),
        (keys.features(device), FeatureVector(
            **common, feature_names=["e1", "e2", "e3", "e4", "e5", "e6", "e7", "e8", "motor"],
            features=features, model_version=0)),
        (keys.learners(device), LearnerOutputs(
            **common, model_version=0, config_version=0, features=features,
            filtered_probabilities=[[0.2, 0.5, 0.3]] * LEARNERS, entropies=[0.9] * LEARNERS)),
        (keys.intent(device), IntentMessage(
            **common, intent=Intent.OPEN, ensemble_probabilities=[0.2, 0.5, 0.3],
            model_version=0, config_version=0)),
        (keys.oracle_status(device), OracleStatus(
            **common, model_version=0, pooled_samples=seq % 40, oracle_updates=0)),
        (keys.motor_command(device), MotorCommandMessage(
            **common, command=MotorCommand.RETRACT_TENDON, source="classifier",
            model_version=0)),
        (keys.motor_state(device), MotorState(
            **common, position_counts=100.0, velocity_counts_per_s=0.0,
            command=MotorCommand.RETRACT_TENDON, holding=False, override_pressed=False,
            wall_time_ns=time.time_ns())),
    ]  # fmt: skip


def payloads(devices: list[str], ticks: int) -> list[list[tuple[str, bytes]]]:
    return [
        [(key, encode(message)) for d in devices for key, message in tick_messages(d, seq)]
        for seq in range(ticks)
    ]


def in_process_rate(path: Path, ticks: list[list[tuple[str, bytes]]]) -> float:
    """Messages per second through the recorder writer's own path, no bus."""
    path, stream = create_output(
        output=path, directory=None, devices=["x"], started=datetime.datetime.now()
    )
    recording = RecordingFile(
        path, stream, chunk_size_bytes=64 * 1024, compression="zstd", metadata={}
    )
    count = 0
    started = time.perf_counter()
    for tick in ticks:
        for key, payload in tick:
            schema = schema_of_topic(key.split("/", 2)[2])
            assert schema is not None
            message = decode(schema, payload)
            recording.write(
                key, schema, payload, log_time_ns=time.time_ns(),
                publish_time_ns=message.sensor_time_ns,  # type: ignore[attr-defined]
                sequence=message.seq,  # type: ignore[attr-defined]
            )  # fmt: skip
            count += 1
    recording.finish({})
    return count / (time.perf_counter() - started)


def batches_of(tick: list[tuple[str, bytes]]) -> list[tuple[str, bytes]]:
    """One tick's (key, payload) pairs as (stream, batch) pairs."""
    items: dict[str, list[BatchItem]] = {}
    for key, payload in tick:
        _root, device, topic = key.split("/", 2)
        items.setdefault(STREAM_OF_TOPIC[topic], []).append(BatchItem(device, topic, payload))
    return [(stream, encode_batch(stream_items)) for stream, stream_items in items.items()]


def run_devices(state: Path, n: int, seconds: float) -> dict[str, float]:
    devices = [f"dev{i}" for i in range(n)]
    ticks = payloads(devices, round(seconds / TICK_S))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    output = state / f"capacity-{n}.mcap"
    with zenoh.open(
        make_zenoh_config(BusSettings(mode="router", listen=[endpoint], connect=[]))
    ) as router:
        del router
        log = (state / f"recorder-{n}.log").open("wb")
        device_args = [arg for d in devices for arg in ("--device", d)]
        recorder = subprocess.Popen(
            [sys.executable, "-m", "orthosis_services.recorder", "--connect", endpoint,
             *device_args, "--output", str(output)],
            stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        with zenoh.open(make_zenoh_config(BusSettings(mode="client", connect=[endpoint]))) as s:
            wait_for_presence(s, [keys.alive(d, "recorder") for d in devices], timeout_s=60)
            # As the services send them: per tick one batch per stream for every device.
            batched = [batches_of(tick) for tick in ticks]
            publishers = {
                stream: s.declare_publisher(
                    keys.batch(stream, "benchmark"), congestion_control=zenoh.CongestionControl.DROP
                )
                for stream in STREAMS
            }
            started = time.monotonic()
            late = 0
            for index, tick_batches in enumerate(batched):
                due = started + index * TICK_S
                if (wait := due - time.monotonic()) > 0:
                    time.sleep(wait)
                elif wait < -TICK_S:
                    late += 1
                for stream, batch in tick_batches:
                    publishers[stream].put(batch)
            publish_s = time.monotonic() - started
            time.sleep(1.0)  # let the last samples arrive before SIGTERM (not a sync point)
            recorder.send_signal(signal.SIGTERM)
            code = recorder.wait(60)
            log.close()
    contents = read_mcap(output)
    stats = contents.metadata_named("recorder_stats")
    written = sum(1 for m in contents.messages if m.topic != "events")
    published = sum(len(tick) for tick in ticks)
    return {
        "published": published,
        "written": written,
        "dropped": int(stats["dropped_queue_full"]),
        "missing_by_seq": int(stats["missing_by_seq"]),
        "publish_s": publish_s,
        "late_ticks": late,
        "exit_code": code,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--max-devices", type=int, default=32)
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the figures here")
    args = parser.parse_args(argv)
    steps: list[dict[str, float]] = []
    with tempfile.TemporaryDirectory(prefix="recorder-bench-") as folder:
        state = Path(folder)
        sample = payloads(["x"], 1000)
        rate = in_process_rate(state / "baseline.mcap", sample)
        per_device = sum(len(tick) for tick in sample) / len(sample) / TICK_S
        print(
            f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
            f"{platform.python_version()}; load average {os.getloadavg()[0]:.2f}; "
            f"{per_device:.0f} messages/s per device at 100 Hz"
        )
        print(
            f"baseline, the write path in one process: {rate:,.0f} messages/s "
            f"= {rate / per_device:.1f} devices"
        )
        n = 1
        sustained = 0
        while n <= args.max_devices:
            result = run_devices(state, n, args.seconds)
            lost = result["published"] - result["written"]
            print(
                f"{n:3d} devices: published {result['published']:8,.0f} in "
                f"{result['publish_s']:.1f} s ({result['late_ticks']} ticks late), written "
                f"{result['written']:8,.0f}, lost {lost:,.0f} (queue full "
                f"{result['dropped']}, missing by seq {result['missing_by_seq']}); "
                f"exit {result['exit_code']}; load {os.getloadavg()[0]:.2f}"
            )
            steps.append({"devices": n, **result, "lost": lost})
            if lost > 0:
                break
            sustained = n
            n *= 2
        print(f"sustained without loss: {sustained} devices at 100 Hz")
        if sustained:
            print(f"ratio sustained / in-process baseline: {sustained / (rate / per_device):.2f}")
        if args.json is not None:
            figures = {
                "max_devices_no_loss": sustained,
                "baseline_messages_per_s": round(rate),
                "messages_per_s_per_device": round(per_device),
                "steps": steps,
            }
            args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
