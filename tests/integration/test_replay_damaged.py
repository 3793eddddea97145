"""Damaged recordings replayed into the live pipeline. A simulated session is recorded through
the real pipeline, then copied damaged: cut at several byte offsets (after the header only,
inside a record's header, mid-chunk), messages reordered (chunks swapped, so sensor time goes
backwards in the file) and duplicated (the same seq recorded twice). A truncated file is
refused, naming the file and the byte where the damage starts (exit code 1), and its repaired
copy replays exactly the intact prefix; a reordered or duplicated one is replayed once per
recorded message in sensor-time order, the replay naming what it found — so the pipeline's
motor commands are those of the intact recording, one per tick, never one more. The services
stay up throughout, and refuse and count a repeated seq and a backwards sensor time."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import zenoh
from mcap.writer import CompressionType, Writer

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis.model.model_file import load_model
from orthosis.studies.evaluation import run_model
from orthosis.wire import keys
from orthosis.wire.keys import Modality
from orthosis.wire.messages import EmgSample, Event, IntentMessage, MotorCommandMessage
from orthosis_services.recordings.mcap_reader import RecordedMessage, read_mcap
from orthosis_services.recordings.mcap_recording import load_mcap_recording
from orthosis_services.recordings.repair import repair
from tests.integration.conftest import Collect, Collector, StartService, put_message

DEVICE = "sim1"
SECONDS = "4"
_CHUNK, _FOOTER = 0x06, 0x02


def records(data: bytes) -> Iterator[tuple[int, int, int]]:
    """(opcode, start, end) of each top-level MCAP record after the magic."""
    offset = 8
    while offset + 9 <= len(data):
        opcode = data[offset]
        end = offset + 9 + int.from_bytes(data[offset + 1 : offset + 9], "little")
        yield opcode, offset, end
        if opcode == _FOOTER:
            return
        offset = end


def rewrite(source: Path, target: Path, messages: list[RecordedMessage]) -> Path:
    """``source``'s schemas, channels and metadata with ``messages``, in small chunks."""
    contents = read_mcap(source)
    with target.open("xb") as stream:
        writer = Writer(stream, chunk_size=8192, compression=CompressionType.ZSTD,
                        use_summary_offsets=False)  # fmt: skip
        assert contents.header is not None
        writer.start(profile=contents.header.profile, library=contents.header.library)
        schemas = {
            old: writer.register_schema(name=s.name, encoding=s.encoding, data=s.data)
            for old, s in contents.schemas.items()
        }
        channels = {
            c.topic: writer.register_channel(c.topic, c.message_encoding, schemas[c.schema_id])
            for c in contents.channels.values()
        }
        for record in contents.metadata:
            writer.add_metadata(record.name, dict(record.metadata))
        for m in messages:
            writer.add_message(channels[m.key], log_time=m.log_time_ns, data=m.payload,
                               publish_time=m.publish_time_ns, sequence=m.sequence)  # fmt: skip
        writer.finish()  # type: ignore[no-untyped-call]  # mcap lacks "-> None"
    return target


def replay(path: Path, target: str, router: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "orthosis_services.replay", str(path), "--map",
         f"{DEVICE}={target}", "--pacing", "lockstep", "--lockstep-window", "8", "--connect",
         router, "--no-progress"],
        capture_output=True, text=True, timeout=180, check=False,
    )  # fmt: skip


def commands_of_replay(
    path: Path, target: str, router: str, commands: Collector[MotorCommandMessage], ticks: range
) -> tuple[list[int], str]:
    """Replay ``path`` as ``target``; the classifier command of each tick (exactly one each)
    and the replay's stderr."""
    done = replay(path, target, router)
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr, done.stderr
    last = ticks[-1]
    commands.expect(lambda m: m.seq == last, what=f"the command of tick {last}", timeout_s=60.0)
    seen = [m for m in [*commands.seen, *commands.drain()] if m.source == "classifier"]
    seqs = [m.seq for m in seen]
    assert sorted(seqs) == list(ticks), "a tick without a command, or with two"
    return [int(m.command) for m in sorted(seen, key=lambda m: m.seq)], done.stderr


def test_damaged_recordings_replay_their_intact_part_once_and_the_services_stay_up(
    tmp_path: Path,
    router_endpoint: str,
    start_service: StartService,
    collect: Collect,
    session: zenoh.Session,
    model_path: Path,
) -> None:
    targets = {case: f"rp{i}" for i, case in enumerate(
        ["intact", "reordered", "duplicated", "prefix_a", "prefix_b", "prefix_c", "refused"]
    )}  # fmt: skip
    served = [DEVICE, *targets.values()]
    device_flags = [flag for device in served for flag in ("--device", device)]
    model_flag = ["--model", str(model_path)]
    services = [
        start_service("motor_bridge", "motor_bridge", served, *device_flags, "--model-version",
                      "0", "--watchdog-timeout-ms", "1000"),
        start_service("oracle", "oracle", served, *device_flags, *model_flag),
        start_service("inference", "inference", served, *device_flags, *model_flag,
                      "--lockstep"),
        start_service("standardiser", "standardiser", served, *device_flags, *model_flag),
    ]  # fmt: skip

    # A live session of the simulated device through the pipeline, recorded.
    recorded = tmp_path / "session.mcap"
    finished = collect(keys.events(DEVICE), Event)
    recorder = start_service(
        "recorder", "recorder", [DEVICE], "--device", DEVICE, "--output", str(recorded)
    )
    start_service("gateway", "gateway", [DEVICE], "--device", DEVICE, "--source", "simulated",
                  "--pacing", "realtime", "--duration-s", SECONDS)  # fmt: skip
    finished.expect(lambda e: e.kind == "source_finished", what="the end", timeout_s=60.0)
    assert recorder.stop() == 0
    contents = read_mcap(recorded)
    assert {"sensors/emg", "label", "intent", "motor/command"} <= {
        m.topic for m in contents.messages
    }

    # The reference: the intact recording in small chunks, and what it must give.
    intact = rewrite(recorded, tmp_path / "intact.mcap", contents.messages)
    recording = load_mcap_recording(intact)
    offline = run_model(load_model(model_path), recording)
    first = int(recording.tick_time_ns[0]) // TICK_PERIOD_NS  # the live seq of the first tick
    ticks = range(first, first + len(offline.commands))
    assert len(ticks) > 200
    messages = contents.messages
    third = len(messages) // 3
    damaged = {
        # Chunks swapped: the second third of the file before the first.
        "reordered": [*messages[third : 2 * third], *messages[:third], *messages[2 * third :]],
        # Every 7th message recorded twice, seq and all (derived topics too: intents, commands).
        "duplicated": [m for i, m in enumerate(messages) for _ in range(2 if i % 7 == 0 else 1)],
    }

    collectors = {
        case: collect(keys.motor_command(target), MotorCommandMessage)
        for case, target in targets.items()
    }
    intents = collect(keys.intent(targets["duplicated"]), IntentMessage)
    reference, _ = commands_of_replay(
        intact, targets["intact"], router_endpoint, collectors["intact"], ticks
    )
    assert reference == [int(c) for c in offline.commands]

    for case, kept in damaged.items():
        path = rewrite(recorded, tmp_path / f"{case}.mcap", kept)
        got, stderr = commands_of_replay(
            path, targets[case], router_endpoint, collectors[case], ticks
        )
        assert got == reference, f"{case}: the pipeline did not see the intact session"
        assert str(path) in stderr, stderr
        named = "out of sensor-time order" if case == "reordered" else "recorded more than once"
        assert named in stderr, stderr
    # The duplicated intents of the file never reached the pipeline: one per tick.
    intent_seqs = [m.seq for m in [*intents.seen, *intents.drain()]]
    assert sorted(intent_seqs) == list(ticks)

    data = intact.read_bytes()
    layout = list(records(data))
    chunks = [(start, end) for opcode, start, end in layout if opcode == _CHUNK]
    assert len(chunks) >= 4
    header_end = layout[0][2]
    cuts = {
        "after the header": header_end,
        "inside a chunk's record header": chunks[len(chunks) // 3][0] + 4,
        "mid-chunk": (chunks[len(chunks) // 2][0] + chunks[len(chunks) // 2][1]) // 2,
        "mid-chunk, the last but one": (chunks[-2][0] + chunks[-2][1]) // 2,
    }
    prefixes = iter(["prefix_a", "prefix_b", "prefix_c"])
    for what, cut in cuts.items():
        path = tmp_path / f"cut-{cut}.mcap"
        path.write_bytes(data[:cut])
        refused = replay(path, targets["refused"], router_endpoint)
        assert refused.returncode == 1, (what, refused.stderr)
        assert "Traceback" not in refused.stderr, refused.stderr
        assert f"{path} is damaged" in refused.stderr
        assert f"of {cut} bytes" in refused.stderr
        assert f"orthosis recording repair {path}" in refused.stderr

        repaired = repair(path).output
        salvaged = read_mcap(repaired).messages
        if what == "after the header":
            assert not salvaged
            again = replay(repaired, targets["refused"], router_endpoint)
            assert again.returncode == 1, again.stderr
            assert "no sensor or label messages" in again.stderr, again.stderr
            continue
        prefix = load_mcap_recording(repaired).n_ticks
        assert 0 < prefix < len(ticks)
        case = next(prefixes)
        got, _ = commands_of_replay(
            repaired, targets[case], router_endpoint, collectors[case], ticks[:prefix]
        )
        assert got == reference[:prefix], f"{what}: not the intact prefix"
    assert next(prefixes, None) is None, "every cut past a chunk leaves a prefix to replay"
    for collector in collectors.values():  # the refused ones never moved the motor
        assert not [m for m in collector.drain() if m.source == "classifier"]
    assert not collectors["refused"].seen

    # Straight onto the bus: a repeated seq and a backwards sensor time are refused, counted.
    target = targets["intact"]
    rejected = collect(keys.events(target), Event)
    last_ns = max(m.publish_time_ns for m in contents.messages)
    emg = [0.1] * 8
    for seq, time_ns in [(10**6, last_ns + 10**7), (10**6, last_ns + 2 * 10**7),
                         (10**6 + 1, last_ns)]:  # fmt: skip
        put_message(session, keys.sensor(target, Modality.EMG), EmgSample(
            device=target, seq=seq, sensor_time_ns=time_ns, kind="envelope", emg=emg
        ))  # fmt: skip
    wanted = {"duplicate_seq", "time_went_backwards"}
    while wanted:
        event = rejected.expect(
            lambda e: e.kind == "rejected" and e.details.get("reason") in wanted,
            what=f"rejections {sorted(wanted)}", timeout_s=15.0,
        )  # fmt: skip
        wanted.discard(event.details["reason"])
    for service in services:
        assert service.process.poll() is None, f"{service.name} died:\n{service.log()}"
