"""MyoDisCo: the reader against an independent read of the published files, the stream built
from a session, energy labelling, the ``#reps=`` selector, and bad input in small files."""

from __future__ import annotations

import csv
import itertools
import re
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from orthosis.datasets.gesture_streams import CROSSFADE_SAMPLES
from orthosis.datasets.myodisco import ACTIVE_FACTOR, load_myodisco_session, read_myodisco_csv
from orthosis.errors import InvalidInputError
from orthosis.intents import Intent
from orthosis.studies.evaluation import load_recording
from tests.real_data import DATA, real_folder

MYODISCO = DATA / "myodisco"


def session(relative: str) -> Path:
    return real_folder(MYODISCO / relative)


def independent_read(path: Path) -> NDArray[np.float64]:
    with path.open(newline="") as handle:
        return np.array([[float(cell) for cell in row] for row in csv.reader(handle)])


def run_lengths(labels: NDArray[np.int8]) -> list[int]:
    changes = np.flatnonzero(np.diff(labels)) + 1
    return [int(v) for v in labels[np.concatenate([[0], changes])]]


# --- the published files ---------------------------------------------------------------


@pytest.mark.data
@pytest.mark.parametrize(
    "relative",
    [
        "S1/day1/R_0_C_4_EMG.csv",
        "S1/day1/R_0_C_5_EMG.csv",
        "S4/day2/R_19_C_9_EMG.csv",
        "S7/positions/4/R_4_C_5_EMG.csv",
    ],
)
def test_reader_matches_the_csv_module(relative: str) -> None:
    path = session(str(Path(relative).parent)) / Path(relative).name
    values = read_myodisco_csv(path)
    expected = independent_read(path)
    assert values.dtype == np.int8
    assert values.shape == expected.shape
    assert 380 <= values.shape[0] <= 420  # about 2 s at 200 Hz
    np.testing.assert_array_equal(values, expected)


@pytest.mark.data
def test_session_stream_structure() -> None:
    folder = session("S1/day1")
    recording = load_myodisco_session(folder, [0, 1, 2], name="S1/day1#reps=0-2")
    files = [folder / f"R_{r}_C_{c}_EMG.csv" for r in range(3) for c in (9, 5, 4)]
    raw = {path.name: independent_read(path) for path in files}
    # Per repetition: rest half, open, rest half, close → 4 holds, 11 seams for 3 reps.
    n_samples = sum(len(v) for v in raw.values()) - 11 * CROSSFADE_SAMPLES
    assert recording.n_ticks == (n_samples - 1) // 2 + 1
    assert recording.labels is not None
    # Gestures in protocol order; relax before, between and after them.
    assert run_lengths(recording.labels) == [0, 1, 0, 2] * 3 + [0]
    # The first ticks lie in the first half of rep 0's rest file: its own 40-sample MAV.
    rest = raw["R_0_C_9_EMG.csv"]
    for tick in (20, 50, 79):  # sample 158: the first seam starts at about 160
        sample = 2 * tick
        np.testing.assert_allclose(
            recording.features[tick], np.abs(rest[sample - 39 : sample + 1]).mean(axis=0)
        )
    # Each gesture is a single run of at least 0.3 s, short of the whole 2 s file.
    changes = np.flatnonzero(np.diff(recording.labels)) + 1
    bounds = np.concatenate([[0], changes, [recording.n_ticks]])
    gesture_runs = [b - a for a, b in itertools.pairwise(bounds)][1::2]
    assert all(30 <= n <= 180 for n in gesture_runs), gesture_runs
    # Labelled gestures carry far more energy than the relax ticks.
    level = recording.features.mean(axis=1)
    relax = np.median(level[recording.labels == Intent.RELAX])
    for intent in (Intent.OPEN, Intent.CLOSE):
        assert np.median(level[recording.labels == intent]) > ACTIVE_FACTOR * relax


@pytest.mark.data
def test_a_repetition_is_labelled_the_same_whichever_others_are_selected() -> None:
    folder = session("S2/day2")
    alone = load_myodisco_session(folder, [0], name="alone")
    more = load_myodisco_session(folder, [0, 7], name="more")
    assert alone.labels is not None
    assert more.labels is not None
    # The one-rep stream is a prefix of the longer one up to its last cross-fade.
    n = alone.n_ticks - CROSSFADE_SAMPLES
    np.testing.assert_array_equal(alone.labels[:n], more.labels[:n])
    np.testing.assert_array_equal(alone.features[:n], more.features[:n])


@pytest.mark.data
def test_reps_selector_through_load_recording() -> None:
    folder = session("S3/positions/2")
    recording = load_recording(f"{folder}#reps=1-2")
    assert recording.name == "S3/positions/2#reps=1-2"
    direct = load_myodisco_session(folder, [1, 2], name="x")
    np.testing.assert_array_equal(recording.features, direct.features)
    assert load_recording(str(folder)).n_ticks > 2 * recording.n_ticks  # 5 reps vs 2


# --- small files written here ------------------------------------------------------------


def write_rows(path: Path, rows: list[list[object]]) -> Path:
    with path.open("w", newline="") as handle:
        csv.writer(handle, lineterminator="\r\n").writerows(rows)
    return path


def good_rows(n: int = 5) -> list[list[object]]:
    return [[(i + c) % 7 - 3 for c in range(8)] for i in range(n)]


@pytest.mark.parametrize(
    ("row", "column", "value", "expected"),
    [
        (3, 5, "abc", "row 3, column 5: 'abc' is not an integer"),
        (1, 1, "1.5", "row 1, column 1: '1.5' is not an integer"),
        (2, 8, "", "row 2, column 8: '' is not an integer"),
        (4, 2, 128, "row 4, column 2: '128' is outside the raw EMG range -128..127"),
        (5, 7, -129, "row 5, column 7: '-129' is outside the raw EMG range -128..127"),
        (2, 3, 10**30, f"row 2, column 3: '{10**30}' is outside the raw EMG range"),
    ],
)
def test_bad_cells_are_named_by_file_row_and_column(
    tmp_path: Path, row: int, column: int, value: object, expected: str
) -> None:
    rows = good_rows()
    rows[row - 1][column - 1] = value
    path = write_rows(tmp_path / "R_0_C_4_EMG.csv", rows)
    with pytest.raises(InvalidInputError) as raised:
        read_myodisco_csv(path)
    message = str(raised.value)
    assert message == f"{path}: {expected}" or message.startswith(f"{path}: {expected}"), message
    assert "\n" not in message


def test_wrong_column_count_and_empty_file(tmp_path: Path) -> None:
    rows = good_rows()
    rows[2] = rows[2][:7]
    short = write_rows(tmp_path / "short.csv", rows)
    with pytest.raises(InvalidInputError, match=re.escape(f"{short}: row 3: 7 fields, expected 8")):
        read_myodisco_csv(short)
    wide = write_rows(tmp_path / "wide.csv", [*good_rows(2), [0] * 9])
    with pytest.raises(InvalidInputError, match=re.escape(f"{wide}: row 3: 9 fields, expected 8")):
        read_myodisco_csv(wide)
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(InvalidInputError, match=re.escape(f"{empty}: empty file")):
        read_myodisco_csv(empty)


def synthetic_session(folder: Path, reps: int) -> Path:
    """Rest files of small noise; gesture files with a 0.6 s burst on channels 0-3 (open)
    or 4-7 (close) in the middle of 2 s."""
    folder.mkdir()
    rng = np.random.default_rng(5)
    for rep in range(reps):
        for cls in (4, 5, 9):
            values = rng.normal(0.0, 2.0, (400, 8))
            if cls != 9:
                channels = slice(0, 4) if cls == 5 else slice(4, 8)
                values[150:270, channels] = rng.normal(0.0, 40.0, (120, 4))
            rows = np.clip(np.round(values), -128, 127).astype(int).tolist()
            write_rows(folder / f"R_{rep}_C_{cls}_EMG.csv", rows)
    return folder


def test_synthetic_session_labels_the_bursts(tmp_path: Path) -> None:
    folder = synthetic_session(tmp_path / "day1", reps=2)
    recording = load_recording(f"{folder}#reps=1")
    assert recording.labels is not None
    assert run_lengths(recording.labels) == [0, 1, 0, 2, 0]
    # The 0.6 s burst (60 ticks) is labelled, lagging by up to the 0.2 s envelope window.
    for intent in (Intent.OPEN, Intent.CLOSE):
        assert 55 <= int(np.sum(recording.labels == intent)) <= 85


def test_session_errors_name_the_folder_and_what_is_missing(tmp_path: Path) -> None:
    folder = synthetic_session(tmp_path / "day1", reps=2)
    with pytest.raises(
        InvalidInputError, match=r"day1: no repetition 4 \(it has repetitions 0..1\)"
    ):
        load_recording(f"{folder}#reps=0,4")
    (folder / "R_1_C_5_EMG.csv").unlink()
    with pytest.raises(InvalidInputError, match=re.escape("day1: missing R_1_C_5_EMG.csv")):
        load_recording(str(folder))
    with pytest.raises(InvalidInputError, match="selector 'cycles' does not apply"):
        load_recording(f"{folder}#cycles=0")
    assert load_recording(f"{folder}#reps=0").n_ticks > 0
