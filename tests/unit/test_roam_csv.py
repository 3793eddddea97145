"""The lab's CSV logs: the real published files, hand-written small files and bad input."""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np
import pytest

from orthosis.datasets.roam_csv import emg_only, load_roam_csv
from orthosis.errors import InvalidInputError
from orthosis.recording import EMG_FEATURE_NAMES, Recording
from tests.real_data import DATA

ROAM_DIR = DATA / "roam-orthosis"
MS = 1_000_000
EMG_HEADER = [f"emg{i}" for i in range(8)]


def roam_file(relative: str) -> Path:
    path = ROAM_DIR / relative
    if not path.is_file():
        pytest.skip(f"real data not present: {path}")
    return path


# --- the published files ---------------------------------------------------------------

# First data rows as printed by `head` on the files (emg0..emg7, then motor_position).
FIRST_ROWS = {
    "2022_09_19/dm_12.csv": [19, 23, 24, 22, 24, 22, 21, 22, -28],
    "2022_11_17/av_12.csv": [22, 24, 22, 24, 23, 35, 39, 42, 14],
    "2022_12_14/jx_00.csv": [21, 27, 25, 51, 39, 24, 23, 26],
}


@pytest.mark.data
@pytest.mark.parametrize("relative", sorted(FIRST_ROWS))
def test_real_file_first_row(relative: str) -> None:
    recording = load_roam_csv(roam_file(relative))
    np.testing.assert_array_equal(recording.features[0], FIRST_ROWS[relative])
    assert recording.name == Path(relative).stem


@pytest.mark.data
@pytest.mark.parametrize(
    ("relative", "has_motor"),
    [("2022_09_19/dm_12.csv", True), ("2022_09_19/dm_21.csv", True),
     ("2022_11_17/av_12.csv", True), ("2022_11_17/av_21.csv", True),
     ("2022_12_14/jx_00.csv", False), ("2022_12_14/jx_01.csv", False),
     ("2022_12_14/jx_02_short.csv", False), ("2022_12_14/jx_30.csv", False),
     ("2022_12_14/jx_60.csv", False)],
)  # fmt: skip
def test_real_files_load_against_an_independent_read(relative: str, has_motor: bool) -> None:
    path = roam_file(relative)
    with path.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    recording = load_roam_csv(path)
    # The dm_* files' pressure and IMU columns are all zero, so only EMG and motor remain.
    expected_names = EMG_FEATURE_NAMES + (("motor",) if has_motor else ())
    assert recording.feature_names == expected_names
    assert recording.n_ticks == len(rows)
    np.testing.assert_array_equal(recording.tick_time_ns, np.arange(len(rows)) * 10 * MS)
    assert recording.labels is not None
    np.testing.assert_array_equal(recording.labels, [int(row["gt"]) for row in rows])
    assert set(np.unique(recording.labels)) == {0, 1, 2}
    np.testing.assert_array_equal(
        recording.features[:, :8], [[float(row[c]) for c in EMG_HEADER] for row in rows]
    )
    if has_motor:
        np.testing.assert_array_equal(
            recording.features[:, 8], [float(row["motor_position"]) for row in rows]
        )


@pytest.mark.data
def test_emg_only_keeps_the_eight_emg_features() -> None:
    recording = load_roam_csv(roam_file("2022_09_19/dm_21.csv"))
    only = emg_only(recording)
    assert only.feature_names == EMG_FEATURE_NAMES
    np.testing.assert_array_equal(only.features, recording.features[:, :8])
    assert only.labels is not None
    assert recording.labels is not None
    np.testing.assert_array_equal(only.labels, recording.labels)


# --- small files written here ------------------------------------------------------------


def write_csv(path: Path, header: list[str], rows: list[list[object]]) -> Path:
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        writer.writerows(rows)
    return path


FULL_HEADER = ["", "gt", "time_elapsed", "imu_roll", "motor_position", *EMG_HEADER,
               "pressure0", "pressure1"]  # fmt: skip


def full_row(index: int, gt: int, imu_roll: float, pressure1: float) -> list[object]:
    emg = [10 * index + channel for channel in range(8)]
    return [index, gt, 2.0 + 0.0101 * index, imu_roll, 100 + index, *emg, 0, pressure1]


def test_every_modality_and_derivatives(tmp_path: Path) -> None:
    rows = [full_row(0, 0, 1.0, 0.5), full_row(1, 1, 1.5, 0.5), full_row(2, 2, 1.0, 2.5)]
    recording = load_roam_csv(write_csv(tmp_path / "sess_07.csv", FULL_HEADER, rows))
    assert recording.name == "sess_07"
    assert recording.feature_names == (*EMG_FEATURE_NAMES, "motor", "d_joint", "d_pressure")
    np.testing.assert_array_equal(recording.tick_time_ns, [0, 10 * MS, 20 * MS])
    assert recording.labels is not None
    np.testing.assert_array_equal(recording.labels, [0, 1, 2])
    np.testing.assert_array_equal(recording.features[:, 8], [100, 101, 102])
    # imu_roll 1.0 → 1.5 → 1.0 over 10 ms steps; pressure0 is all zero, so pressure1 is used.
    np.testing.assert_allclose(recording.features[:, 9], [0.0, 50.0, -50.0])
    np.testing.assert_allclose(recording.features[:, 10], [0.0, 0.0, 200.0])
    np.testing.assert_array_equal(recording.features[2, :8], [20, 21, 22, 23, 24, 25, 26, 27])


def test_all_zero_and_missing_columns_are_absent(tmp_path: Path) -> None:
    header = ["", "gt", *EMG_HEADER, "motor_position", "imu_roll"]
    rows = [[i, 0, *range(1, 9), 0, 0.0] for i in range(3)]
    recording = load_roam_csv(write_csv(tmp_path / "quiet.csv", header, rows))
    assert recording.feature_names == EMG_FEATURE_NAMES


def bad_file(tmp_path: Path, *, column: str, row: int, value: object) -> Path:
    """A valid five-row file with one cell replaced (``row`` counts data rows from 1)."""
    rows = [full_row(i, i % 3, 0.0, 0.0) for i in range(5)]
    rows[row - 1][FULL_HEADER.index(column)] = value
    return write_csv(tmp_path / "jx_00.csv", FULL_HEADER, rows)


@pytest.mark.parametrize(
    ("column", "row", "value", "expected"),
    [
        ("emg3", 4, "abc", "row 4, column 'emg3': 'abc' is not a number"),
        ("emg0", 2, "", "row 2, column 'emg0': '' is not a number"),
        ("motor_position", 5, "nan", "row 5, column 'motor_position': 'nan' is not a finite"),
        ("imu_roll", 1, "inf", "row 1, column 'imu_roll': 'inf' is not a finite number"),
        ("gt", 3, 3, "row 3, column 'gt': '3' is not an intent label"),
        ("gt", 2, "1.5", "row 2, column 'gt': '1.5' is not an intent label"),
        ("gt", 2, "open", "row 2, column 'gt': 'open' is not a number"),
        ("time_elapsed", 4, 1.0, "row 4, column 'time_elapsed': '1.0' is earlier than"),
        ("time_elapsed", 3, "-inf", "row 3, column 'time_elapsed': '-inf' is not a finite"),
        ("", 3, 7, "row 3, column '': '7' is not the row index 2"),
    ],
)
def test_bad_cells_are_named_by_file_row_and_column(
    tmp_path: Path, column: str, row: int, value: object, expected: str
) -> None:
    path = bad_file(tmp_path, column=column, row=row, value=value)
    with pytest.raises(InvalidInputError) as raised:
        load_roam_csv(path)
    message = str(raised.value)
    assert message.startswith(f"jx_00.csv: {expected}"), message
    assert "\n" not in message


@pytest.mark.parametrize("missing", ["gt", "emg3"])
def test_missing_required_column(tmp_path: Path, missing: str) -> None:
    header = [name for name in FULL_HEADER if name != missing]
    rows = [[cell for name, cell in zip(FULL_HEADER, full_row(0, 0, 0.0, 0.0), strict=True)
             if name != missing]]  # fmt: skip
    path = write_csv(tmp_path / "short.csv", header, rows)
    with pytest.raises(
        InvalidInputError, match=re.escape(f"short.csv: header: missing column '{missing}'")
    ):
        load_roam_csv(path)


def test_ragged_row_empty_file_and_header_only(tmp_path: Path) -> None:
    rows = [full_row(0, 0, 0.0, 0.0), full_row(1, 0, 0.0, 0.0)[:-1]]
    ragged = write_csv(tmp_path / "ragged.csv", FULL_HEADER, rows)
    with pytest.raises(
        InvalidInputError, match=re.escape("ragged.csv: row 2: 14 fields, the header has 15")
    ):
        load_roam_csv(ragged)
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(InvalidInputError, match=re.escape("empty.csv: empty file")):
        load_roam_csv(empty)
    header_only = write_csv(tmp_path / "header.csv", FULL_HEADER, [])
    with pytest.raises(InvalidInputError, match=re.escape("header.csv: no data rows")):
        load_roam_csv(header_only)


def test_duplicate_column(tmp_path: Path) -> None:
    path = write_csv(tmp_path / "dup.csv", [*FULL_HEADER, "emg2"], [])
    with pytest.raises(
        InvalidInputError, match=re.escape("dup.csv: header: column 'emg2' appears twice")
    ):
        load_roam_csv(path)


def test_emg_only_is_idempotent_and_needs_emg(tmp_path: Path) -> None:
    recording = load_roam_csv(write_csv(tmp_path / "ok.csv", FULL_HEADER, [full_row(0, 0, 0, 0)]))
    only = emg_only(recording)
    assert emg_only(only).feature_names == EMG_FEATURE_NAMES
    motor_only = Recording(
        name="m", tick_time_ns=recording.tick_time_ns, features=recording.features[:, 8:9],
        feature_names=("motor",), labels=None,
    )  # fmt: skip
    with pytest.raises(InvalidInputError, match="recording 'm' has no feature 'e1'"):
        emg_only(motor_only)
