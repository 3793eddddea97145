"""Reading, repairing and refusing MCAP recordings, on real files written by the recorder's
own writer (and, for foreign and newer files, by the mcap library directly): truncated,
never-finished, corrupt, foreign and newer-schema files each get their clear error, and
repair turns every damaged kind into a valid file holding a prefix of what was written."""

from __future__ import annotations

import datetime
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer

from orthosis.intents import Intent, MotorCommand
from orthosis.wire import keys
from orthosis.wire.messages import (
    EmgSample,
    LabelSample,
    Message,
    MotorCommandMessage,
    encode,
)
from orthosis.wire.topic_schemas import json_schema_bytes
from orthosis_services.recorder.recording_file import RecordingFile, create_output
from orthosis_services.recordings.errors import (
    DamagedRecordingError,
    ForeignRecordingError,
    NewerSchemaError,
    RecordingsError,
)
from orthosis_services.recordings.mcap_reader import read_mcap
from orthosis_services.recordings.mcap_recording import load_mcap_recording
from orthosis_services.recordings.recording_info import summarise
from orthosis_services.recordings.repair import repair
from orthosis_services.replay import replay_command
from tests.mcap_doctor import assert_doctor_passes

DEVICE = "d1"
MS = 1_000_000
TICKS = 600


def session_messages() -> list[tuple[str, Message]]:
    """6 s of one device: label, envelope EMG and the command it led to, at every tick."""
    out: list[tuple[str, Message]] = []
    for seq in range(TICKS):
        t = seq * 10 * MS
        intent = Intent((seq // 100) % 3)
        out.append(
            (keys.label(DEVICE), LabelSample(device=DEVICE, seq=seq, sensor_time_ns=t,
                                             intent=intent))
        )  # fmt: skip
        emg = [float(seq % 5) + channel for channel in range(8)]
        out.append(
            (keys.sensor(DEVICE, keys.Modality.EMG),
             EmgSample(device=DEVICE, seq=seq, sensor_time_ns=t, kind="envelope", emg=emg))
        )  # fmt: skip
        command = MotorCommand.RETRACT_TENDON if intent == Intent.OPEN else MotorCommand(0)
        out.append(
            (keys.motor_command(DEVICE),
             MotorCommandMessage(device=DEVICE, seq=seq, sensor_time_ns=t, command=command,
                                 source="classifier", model_version=0))
        )  # fmt: skip
    return out


def write_session(path: Path, *, finish: bool = True, chunk_size_bytes: int = 4096) -> int:
    """The session through ``RecordingFile``, flushed every 100 messages as the recorder's
    writer does on its timer; returns the number of messages written."""
    path, stream = create_output(
        output=path, directory=None, devices=[DEVICE], started=datetime.datetime.now()
    )
    recording = RecordingFile(
        path, stream, chunk_size_bytes=chunk_size_bytes, compression="zstd",
        metadata={"devices": DEVICE},
    )  # fmt: skip
    messages = session_messages()
    for index, (key, message) in enumerate(messages):
        time_ns: int = message.sensor_time_ns  # type: ignore[attr-defined]
        recording.write(
            key, type(message), encode(message), log_time_ns=time_ns + MS,
            publish_time_ns=time_ns, sequence=getattr(message, "seq", None),
        )  # fmt: skip
        if index % 100 == 99:
            recording.flush()
    if finish:
        recording.finish({"messages_written": str(len(messages))})
    else:
        recording.abandon()  # what a SIGKILL leaves: flushed chunks, no summary
    return len(messages)


@pytest.fixture
def finished(tmp_path: Path) -> Path:
    path = tmp_path / "session.mcap"
    write_session(path)
    return path


def test_a_finished_recording_reads_back_in_full(finished: Path) -> None:
    contents = read_mcap(finished)
    assert contents.complete
    assert len(contents.messages) == 3 * TICKS
    assert contents.metadata_named("recording") == {"devices": DEVICE}
    expected = [encode(message) for _key, message in session_messages()]
    assert [m.payload for m in contents.messages] == expected
    assert contents.messages[0].log_time_ns == MS  # receive time, sensor time 0
    assert contents.messages[0].publish_time_ns == 0
    (accuracy,) = summarise(contents).accuracy
    assert accuracy.ticks == TICKS
    assert 0.0 < accuracy.motor_command_accuracy <= 1.0
    assert_doctor_passes(finished)


def test_the_mcap_recording_has_one_tick_per_emg_sample_with_its_label(finished: Path) -> None:
    recording = load_mcap_recording(finished)
    assert recording.n_ticks == TICKS
    assert recording.features[7, 0] == 7 % 5
    assert recording.labels is not None
    assert recording.labels[250] == Intent.CLOSE
    assert recording.feature_names[:2] == ("e1", "e2")


@pytest.mark.parametrize("keep", [0.3, 0.6, 0.95])
def test_a_truncated_recording_is_refused_with_the_repair_hint_then_repaired(
    tmp_path: Path, finished: Path, keep: float
) -> None:
    data = finished.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(DamagedRecordingError, match=r"orthosis recording repair .*cut\.mcap"):
        read_mcap(cut)
    result = repair(cut)
    assert not result.was_complete
    assert_doctor_passes(result.output)
    salvaged = read_mcap(result.output)
    assert salvaged.complete
    expected = [encode(message) for _key, message in session_messages()]
    payloads = [m.payload for m in salvaged.messages]
    assert 0 < len(payloads) <= len(expected)
    if keep < 0.9:  # a cut in the summary at the end loses no message
        assert len(payloads) < len(expected)
    assert payloads == expected[: len(payloads)], "the salvage is a prefix of what was written"
    assert salvaged.metadata_named("repair")["messages_salvaged"] == str(len(payloads))


def test_a_never_finished_recording_loses_at_most_its_open_chunk(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    written = write_session(path, finish=False)
    with pytest.raises(DamagedRecordingError, match="never finished"):
        read_mcap(path)
    result = repair(path)
    assert_doctor_passes(result.output)
    # Flushed every 100 messages: everything flushed is salvaged.
    assert result.messages == written
    with pytest.raises(RecordingsError, match="exists"):
        repair(path)


def test_a_corrupt_recording_is_refused_and_repair_keeps_what_precedes_the_damage(
    tmp_path: Path, finished: Path
) -> None:
    with finished.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    chunks = summary.chunk_indexes
    assert len(chunks) > 2
    # Inside the compressed records of a middle chunk: only its CRC can tell.
    middle = chunks[len(chunks) // 2].chunk_start_offset + 100
    data = bytearray(finished.read_bytes())
    data[middle : middle + 64] = bytes(64)
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(bytes(data))
    with pytest.raises(DamagedRecordingError, match="orthosis recording repair"):
        read_mcap(corrupt)
    result = repair(corrupt)
    assert_doctor_passes(result.output)
    assert 0 < result.messages < 3 * TICKS


def test_a_file_that_is_not_mcap_is_refused_as_such(tmp_path: Path) -> None:
    path = tmp_path / "notes.mcap"
    path.write_text("time_elapsed,emg0\n0.0,1\n")
    with pytest.raises(ForeignRecordingError, match="not an MCAP file"):
        read_mcap(path)
    with pytest.raises(ForeignRecordingError, match="not an MCAP file"):
        repair(path)


def _mcap_with(path: Path, *, schema: str, topic: str, payload: bytes) -> Path:
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="someone else")
        schema_id = writer.register_schema(
            name=schema, encoding=SchemaEncoding.JSONSchema, data=json_schema_bytes(EmgSample)
        )
        channel = writer.register_channel(
            topic=topic, message_encoding=MessageEncoding.JSON, schema_id=schema_id
        )
        writer.add_message(channel, log_time=0, data=payload, publish_time=0)
        writer.finish()  # type: ignore[no-untyped-call]  # mcap lacks "-> None"
    return path


def test_a_foreign_mcap_file_is_refused_naming_what_is_foreign(tmp_path: Path) -> None:
    path = _mcap_with(
        tmp_path / "robot.mcap", schema="sensor_msgs/Imu", topic="/imu", payload=b"{}"
    )
    with pytest.raises(ForeignRecordingError, match=r"sensor_msgs/Imu.*not one of ours"):
        read_mcap(path)
    topic = _mcap_with(
        tmp_path / "topic.mcap", schema="orthosis.EmgSample.v1", topic="/imu", payload=b"{}"
    )
    with pytest.raises(ForeignRecordingError, match="'/imu' is not orthosis/<device>/"):
        read_mcap(topic)


def test_a_recording_of_a_newer_schema_version_is_refused_naming_both_versions(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    payload = b'{"schema_version":2,"device":"d1","seq":0,"sensor_time_ns":0}'
    path = _mcap_with(
        tmp_path / "future.mcap",
        schema="orthosis.EmgSample.v2",
        topic=keys.sensor(DEVICE, keys.Modality.EMG),
        payload=payload,
    )
    with pytest.raises(NewerSchemaError, match=r"schema version 2 .*reads schema version 1"):
        read_mcap(path)
    code = replay_command.main([str(path), "--connect", "tcp/127.0.0.1:9", "--no-progress"])
    assert code == 1
    error = capsys.readouterr().err
    assert "schema version 2" in error
    assert "schema version 1" in error
