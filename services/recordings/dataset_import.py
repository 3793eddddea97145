"""Import of the lab CSV logs and the two gesture data sets into MCAP recordings laid out as a
live session: the sensor topics and the label topic of one device, ``log_time`` =
``publish_time`` = sensor time, so that one replay path and one reader serve every source.

- A lab CSV becomes what the gateway's CSV source publishes (100 Hz envelope EMG, motor,
  joint angle and pressure where present, labels), row ``i`` at ``i · 10 ms``.
- A MyoDisCo or Côté-Allard session becomes its continuous protocol stream (the holds joined
  as ``orthosis.datasets.gesture_streams`` joins them) as 200 Hz *raw* EMG with a label per
  sample: the feature stage then computes exactly the envelopes the data-set loader does.

Selectors are those of ``orthosis evaluate`` (``#reps=``, ``#cycles=``, ``#seconds=``); a
``#seconds`` window keeps the samples inside it, timestamps unchanged.
"""

from __future__ import annotations

import datetime
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import orthosis
from orthosis.datasets.gesture_streams import RAW_SAMPLE_PERIOD_NS, Hold, crossfade
from orthosis.datasets.myoarmband import is_myoarmband_session, myoarmband_session_holds
from orthosis.datasets.myodisco import is_myodisco_session, myodisco_session_holds
from orthosis.datasets.recording_source import SourceSelector, parse_source
from orthosis.errors import InvalidInputError
from orthosis.intents import Intent
from orthosis.wire import keys
from orthosis.wire.messages import encode
from orthosis_services.gateway.csv_source import CsvSource
from orthosis_services.gateway.sources import EmgReading, LabelReading, Reading
from orthosis_services.recorder.recording_file import RecorderError, RecordingFile, create_output
from orthosis_services.recordings.errors import RecordingsError
from orthosis_services.recordings.sensor_readings import reading_message

IMPORTER = f"orthosis-import {orthosis.__version__}"
_CHUNK_SIZE_BYTES = 1024 * 1024  # an import is not crash-prone: large chunks read faster


@dataclass(frozen=True)
class ImportResult:
    path: Path
    source: str
    device: str
    messages: dict[str, int]
    duration_s: float


class _StrictReport:
    """A source's problems are import errors: an import never silently skips input."""

    def problem(self, reason: str, text: str, *, count: int = 1) -> None:
        raise RecordingsError(f"{reason}: {text}")

    def notice(self, kind: str, text: str, *, severity: str = "info") -> None:
        """Notices (device reboots) do not occur in files."""


def source_readings(selector: SourceSelector) -> tuple[str, Iterator[Reading]]:
    """What to import from a parsed source: its kind and its readings in sensor-time order."""
    path = selector.path
    if not path.exists():
        raise RecordingsError(f"{path}: no such file or folder")
    if path.is_file() and path.suffix.lower() == ".csv":
        if selector.reps is not None or selector.cycles is not None:
            raise RecordingsError(f"{path}: only #seconds= applies to a lab .csv")
        source = CsvSource(path)
        return "lab-csv", source.readings(threading.Event(), _StrictReport())
    if is_myodisco_session(path):
        if selector.cycles is not None:
            raise RecordingsError(f"{path}: selector 'cycles' does not apply to a MyoDisCo folder")
        return "myodisco", _raw_readings(myodisco_session_holds(path, selector.reps))
    if is_myoarmband_session(path):
        if selector.reps is not None:
            raise RecordingsError(f"{path}: selector 'reps' does not apply to a Côté-Allard folder")
        return "myoarmband", _raw_readings(myoarmband_session_holds(path, selector.cycles))
    raise RecordingsError(
        f"{path}: not an importable source (a lab .csv, a MyoDisCo folder of "
        "R_<rep>_C_<cls>_EMG.csv or a Côté-Allard folder of classe_<i>.dat)"
    )


def _raw_readings(holds: list[Hold]) -> Iterator[Reading]:
    joined = crossfade(holds)
    raw = joined.raw.tolist()
    labels = joined.labels.tolist()
    for index, (frame, label) in enumerate(zip(raw, labels, strict=True)):
        time_ns = index * RAW_SAMPLE_PERIOD_NS
        yield LabelReading(time_ns, Intent(label))
        yield EmgReading(time_ns, "raw", tuple(frame))


def _within(readings: Iterator[Reading], seconds: tuple[float, float]) -> Iterator[Reading]:
    start_ns = round(seconds[0] * 1e9)
    end_ns = math.inf if math.isinf(seconds[1]) else round(seconds[1] * 1e9)
    for reading in readings:
        if start_ns <= reading.sensor_time_ns < end_ns:
            yield reading


def import_source(source: str, output: Path, *, device: str) -> ImportResult:
    """Write ``source`` (a path with optional selectors) as a recording of ``device`` into
    ``output`` (never overwritten). The file is removed again if the import fails."""
    try:
        keys.check_device_id(device)
        selector = parse_source(source)
        kind, readings = source_readings(selector)
    except InvalidInputError as error:
        raise RecordingsError(str(error)) from None
    if selector.seconds is not None:
        readings = _within(readings, selector.seconds)
    try:
        path, stream = create_output(
            output=output, directory=None, devices=[device], started=datetime.datetime.now()
        )
        recording = RecordingFile(
            path,
            stream,
            chunk_size_bytes=_CHUNK_SIZE_BYTES,
            compression="zstd",
            metadata={
                "devices": device,
                "source": source,
                "source_kind": kind,
                "software": IMPORTER,
                "imported_wall_time_ns": str(time.time_ns()),
            },
            library=IMPORTER,
        )
    except RecorderError as error:
        raise RecordingsError(str(error)) from None
    seqs: dict[str, int] = {}
    times: list[int] = []
    try:
        for reading in readings:
            key, message = reading_message(device, seqs.get(_topic(reading), 0), reading)
            seqs[_topic(reading)] = message.seq + 1
            recording.write(
                key,
                type(message),
                encode(message),
                log_time_ns=message.sensor_time_ns,
                publish_time_ns=message.sensor_time_ns,
                sequence=message.seq,
            )
            times.append(message.sensor_time_ns)
        if not times:
            raise RecordingsError(f"{source}: nothing to import (the selection is empty)")
        recording.finish({"messages_written": str(recording.messages_written)})
    except (RecordingsError, InvalidInputError, OSError) as error:
        recording.abandon()
        path.unlink(missing_ok=True)
        raise RecordingsError(f"importing {source} failed: {error}") from None
    span = (max(times) - min(times)) / 1e9
    return ImportResult(path, source, device, dict(recording.message_counts), span)


def _topic(reading: Reading) -> str:
    if isinstance(reading, EmgReading):
        return "emg"
    if isinstance(reading, LabelReading):
        return "label"
    return reading.modality.value
