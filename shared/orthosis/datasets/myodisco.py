"""Reader of MyoDisCo session folders (GitHub ``LibEMG/MyoDisCo``; Eddy et al., J. Neural Eng.
2024): headerless CSVs of raw 200 Hz Myo EMG, one brief gesture per file, into labelled
continuous streams (``gesture_streams``) with strict, row-precise validation.

Which part of a gesture file is the gesture
-------------------------------------------
Each ``R_<rep>_C_<cls>_EMG.csv`` holds about 2 s, but the gesture itself is a burst of
0.4–1.8 s somewhere inside it, with rest before and after (measured on all subjects: over
half of a typical file is at rest level). Labelling the whole file "open" or "close" would
call a second of visible rest a gesture, so a tick is labelled by energy instead:

- the session's rest level is the median channel-mean envelope (0.2 s MAV, the feature
  stage's) over *all* its rest files (``C_9``), so a repetition's labels do not depend on
  which other repetitions are selected;
- in a gesture file, samples whose channel-mean envelope exceeds ``ACTIVE_FACTOR`` (3) × the
  rest level are active; gaps of up to 0.1 s are closed and the longest active run is the
  gesture, the rest of the file relax. Rest files are relax throughout.

At 3× every gesture file of S1–S7 has an active run of at least 0.44 s, while rest files
exceed the level in under 4 % of their samples (isolated spikes, mostly S5). The threshold
uses the same trailing envelope the classifier sees, so a label never asks for a class
before the features can show it.
"""

from __future__ import annotations

import csv
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from orthosis.datasets.gesture_streams import (
    INT8_RANGE,
    Hold,
    Repetition,
    activation,
    active_span,
    first_outside_raw_range,
    protocol_holds,
    stream_recording,
)
from orthosis.errors import InvalidInputError
from orthosis.features.feature_stage import EMG_CHANNELS
from orthosis.intents import Intent
from orthosis.recording import Recording

CLOSE_CLASS = 4
OPEN_CLASS = 5
REST_CLASS = 9
CLASS_INTENTS = {REST_CLASS: Intent.RELAX, OPEN_CLASS: Intent.OPEN, CLOSE_CLASS: Intent.CLOSE}
ACTIVE_FACTOR = 3.0
MAX_GAP_SAMPLES = 20  # 0.1 s at 200 Hz
FILE_PATTERN = re.compile(r"R_(\d+)_C_(\d+)_EMG\.csv")


def read_myodisco_csv(path: str | os.PathLike[str]) -> NDArray[np.int8]:
    """One file's raw EMG (n, 8) int8; ``InvalidInputError`` names file, row and column
    (both counted from 1) of the first bad cell."""
    file = Path(path)
    with file.open(newline="") as handle:
        rows = list(csv.reader(handle))
    if not rows:
        raise InvalidInputError(f"{file}: empty file, expected rows of {EMG_CHANNELS} EMG values")
    for i, row in enumerate(rows):
        if len(row) != EMG_CHANNELS:
            raise InvalidInputError(
                f"{file}: row {i + 1}: {len(row)} fields, expected {EMG_CHANNELS}"
            )
    try:
        values = np.array(rows, dtype=np.int64)
    except (ValueError, OverflowError):
        values = _parse_cell_by_cell(file, rows)
    if (outside := first_outside_raw_range(values)) is not None:
        i, j = outside
        raise InvalidInputError(
            f"{file}: row {i + 1}, column {j + 1}: {rows[i][j]!r} is outside "
            f"the raw EMG range {INT8_RANGE[0]}..{INT8_RANGE[1]}"
        )
    return values.astype(np.int8)


def _parse_cell_by_cell(file: Path, rows: list[list[str]]) -> NDArray[np.int64]:
    # numpy does not say which cell failed; find it.
    values = np.empty((len(rows), EMG_CHANNELS), dtype=np.int64)
    for i, row in enumerate(rows):
        for j, cell in enumerate(row):
            try:
                number = int(cell)
            except ValueError:
                raise InvalidInputError(
                    f"{file}: row {i + 1}, column {j + 1}: {cell!r} is not an integer"
                ) from None
            # Anything beyond int64 is far outside int8 too; clip so the range check names it.
            values[i, j] = max(min(number, 2**62), -(2**62))
    return values


def is_myodisco_session(directory: Path) -> bool:
    """Whether ``directory`` holds MyoDisCo files (``R_<rep>_C_<cls>_EMG.csv``)."""
    return directory.is_dir() and any(
        FILE_PATTERN.fullmatch(p.name) for p in directory.iterdir() if p.is_file()
    )


def session_files(directory: Path) -> dict[int, dict[int, Path]]:
    """repetition → class → file, for the rest / open / close classes present."""
    files: dict[int, dict[int, Path]] = {}
    for path in sorted(directory.iterdir()):
        match = FILE_PATTERN.fullmatch(path.name)
        if match and int(match[2]) in CLASS_INTENTS:
            files.setdefault(int(match[1]), {})[int(match[2])] = path
    if not files:
        raise InvalidInputError(f"{directory}: no MyoDisCo files R_<rep>_C_<4|5|9>_EMG.csv")
    return dict(sorted(files.items()))


def rest_level(rest_raws: Sequence[NDArray[np.float64]]) -> float:
    """Median channel-mean envelope over every rest recording (n_i, 8) of a session."""
    return float(np.median(np.concatenate([activation(raw) for raw in rest_raws])))


def gesture_hold(path: Path, intent: Intent, threshold: float) -> Hold:
    """A gesture file as a hold: its longest active run labelled ``intent``, else relax."""
    raw = _raw(path)
    labels = np.full(raw.shape[0], int(Intent.RELAX), dtype=np.int8)
    span = active_span(activation(raw), threshold, max_gap=MAX_GAP_SAMPLES)
    if span is not None:
        labels[span[0] : span[1]] = int(intent)
    return Hold(str(path), raw, labels)


def load_myodisco_session(
    directory: str | os.PathLike[str], reps: Sequence[int] | None = None, *, name: str
) -> Recording:
    """The repetitions ``reps`` (all if None) of one session folder, in the order given,
    as one labelled stream named ``name``."""
    return stream_recording(name, myodisco_session_holds(directory, reps))


def myodisco_session_holds(
    directory: str | os.PathLike[str], reps: Sequence[int] | None = None
) -> list[Hold]:
    """The holds of ``load_myodisco_session`` in protocol order, before they are joined (the
    200 Hz raw stream an importer writes as sensor messages)."""
    folder = Path(directory)
    files = session_files(folder)
    chosen = list(files) if reps is None else list(reps)
    for rep in chosen:
        if rep not in files:
            raise InvalidInputError(
                f"{folder}: no repetition {rep} (it has repetitions {min(files)}..{max(files)})"
            )
        for cls in CLASS_INTENTS:
            if cls not in files[rep]:
                raise InvalidInputError(f"{folder}: missing R_{rep}_C_{cls}_EMG.csv")
    rest_raws = {
        rep: _raw(by_class[REST_CLASS]) for rep, by_class in files.items() if REST_CLASS in by_class
    }
    threshold = ACTIVE_FACTOR * rest_level(list(rest_raws.values()))
    repetitions = [
        Repetition(
            rest=Hold.whole(str(files[rep][REST_CLASS]), rest_raws[rep], Intent.RELAX),
            open=gesture_hold(files[rep][OPEN_CLASS], Intent.OPEN, threshold),
            close=gesture_hold(files[rep][CLOSE_CLASS], Intent.CLOSE, threshold),
        )
        for rep in chosen
    ]
    return protocol_holds(repetitions)


def _raw(path: Path) -> NDArray[np.float64]:
    return read_myodisco_csv(path).astype(np.float64)
