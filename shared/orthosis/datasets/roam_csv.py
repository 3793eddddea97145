"""Reader of the orthosis lab's CSV session logs (GitHub ``jingxixu/multitask_intent_inferal``,
``collected_data/``) into labelled ``Recording`` values, with strict, row-precise validation."""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import NoReturn

import numpy as np
from numpy.typing import NDArray

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis.errors import InvalidInputError
from orthosis.features.feature_stage import tick_derivative
from orthosis.intents import Intent
from orthosis.recording import EMG_FEATURE_NAMES, Recording

INDEX_COLUMN = ""  # pandas' unnamed index column, the logger's tick counter
LABEL_COLUMN = "gt"
TIME_COLUMN = "time_elapsed"
EMG_COLUMNS = tuple(f"emg{i}" for i in range(8))
MOTOR_COLUMN = "motor_position"
# The logger writes one angle, the finger IMU's roll, and two fingertip pressure channels
# (besides smoothed copies, ``filtered_pressure*``). The first non-zero candidate is used.
# The logger's own ``imu_roll_derivative`` / ``pressure_derivative`` are ignored on purpose:
# differentiating here with ``tick_derivative`` gives the very features the live feature
# stage computes. In the published files all of these columns are zero (hence absent).
JOINT_ANGLE_COLUMNS = ("imu_roll",)
PRESSURE_COLUMNS = ("pressure0", "pressure1")
REQUIRED_COLUMNS = (LABEL_COLUMN, *EMG_COLUMNS)


def load_roam_csv(path: str | os.PathLike[str]) -> Recording:
    """Read one session log; the recording is named after the file stem.

    Row ``i`` (0-based) is tick ``i``: ``tick_time_ns = i · 10 ms``. Features are e1..e8
    (from emg0..emg7), then motor, d_joint and d_pressure for each modality whose column
    exists and is not all zero. Raises ``InvalidInputError`` naming file, row and column.
    """
    file = Path(path)
    with file.open(newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        rows = list(reader)
    table = _Table(file.name, header, rows)

    if INDEX_COLUMN in table.columns:
        index = table.numbers(INDEX_COLUMN)
        expected = np.arange(table.n_rows, dtype=np.float64)
        if not np.array_equal(index, expected):
            row = int(np.argmax(index != expected))
            table.fail(row, INDEX_COLUMN, f"is not the row index {row} (rows count 0, 1, 2, …)")
    labels = table.numbers(LABEL_COLUMN)
    valid = np.isin(labels, [int(intent) for intent in Intent])
    if not np.all(valid):
        row = int(np.argmax(~valid))
        table.fail(row, LABEL_COLUMN, "is not an intent label (0 relax, 1 open, 2 close)")
    # ``time_elapsed`` is the logger's wall clock and jitters by about ±1 ms around the
    # 10 ms rows, so it is checked for sanity but not used: the rows themselves are the
    # logger's 100 Hz ticks, and the tick grid must be exact for the median filter window.
    if TIME_COLUMN in table.columns:
        elapsed = table.numbers(TIME_COLUMN)
        backwards = np.diff(elapsed) < 0
        if np.any(backwards):
            row = int(np.argmax(backwards)) + 1
            table.fail(row, TIME_COLUMN, f"is earlier than the previous row's {elapsed[row - 1]}")

    columns = [table.numbers(name) for name in EMG_COLUMNS]
    names = list(EMG_FEATURE_NAMES)
    motor = table.nonzero_numbers((MOTOR_COLUMN,))
    if motor is not None:
        columns.append(motor)
        names.append("motor")
    joint_angle = table.nonzero_numbers(JOINT_ANGLE_COLUMNS)
    if joint_angle is not None:
        columns.append(tick_derivative(joint_angle))
        names.append("d_joint")
    pressure = table.nonzero_numbers(PRESSURE_COLUMNS)
    if pressure is not None:
        columns.append(tick_derivative(pressure))
        names.append("d_pressure")

    return Recording(
        name=file.stem,
        tick_time_ns=np.arange(table.n_rows, dtype=np.int64) * TICK_PERIOD_NS,
        features=np.column_stack(columns),
        feature_names=tuple(names),
        labels=labels.astype(np.int8),
    )


def emg_only(recording: Recording) -> Recording:
    """The recording with only e1..e8, as the single-learner (SE) methods use."""
    missing = [name for name in EMG_FEATURE_NAMES if name not in recording.feature_names]
    if missing:
        raise InvalidInputError(f"recording {recording.name!r} has no feature {missing[0]!r}")
    columns = [recording.feature_names.index(name) for name in EMG_FEATURE_NAMES]
    return Recording(
        name=recording.name,
        tick_time_ns=recording.tick_time_ns.copy(),
        features=recording.features[:, columns],
        feature_names=EMG_FEATURE_NAMES,
        labels=None if recording.labels is None else recording.labels.copy(),
    )


class _Table:
    """The raw text cells of one CSV, with column access that reports file, row and column."""

    def __init__(self, file_name: str, header: list[str] | None, rows: list[list[str]]) -> None:
        self.file_name = file_name
        if header is None:
            raise InvalidInputError(f"{file_name}: empty file, expected a header row")
        self.columns = {name: j for j, name in enumerate(header)}
        if len(self.columns) != len(header):
            duplicate = next(name for name in header if header.count(name) > 1)
            raise InvalidInputError(f"{file_name}: header: column {duplicate!r} appears twice")
        missing = [name for name in REQUIRED_COLUMNS if name not in self.columns]
        if missing:
            raise InvalidInputError(f"{file_name}: header: missing column {missing[0]!r}")
        if not rows:
            raise InvalidInputError(f"{file_name}: no data rows after the header")
        for i, row in enumerate(rows):
            if len(row) != len(header):
                raise InvalidInputError(
                    f"{file_name}: row {i + 1}: {len(row)} fields, the header has {len(header)}"
                )
        self.rows = rows
        self.n_rows = len(rows)

    def fail(self, row: int, column: str, problem: str) -> NoReturn:
        """Raise for 0-based data row ``row``; messages count data rows from 1."""
        cell = self.rows[row][self.columns[column]]
        raise InvalidInputError(
            f"{self.file_name}: row {row + 1}, column {column!r}: {cell!r} {problem}"
        )

    def numbers(self, column: str) -> NDArray[np.float64]:
        """Column ``column`` (n,) as finite float64."""
        j = self.columns[column]
        cells = [row[j] for row in self.rows]
        try:
            values = np.array(cells, dtype=np.float64)
        except ValueError:
            # numpy does not say which cell failed; find it (or parse what numpy refused).
            values = np.empty(len(cells))
            for i, cell in enumerate(cells):
                try:
                    values[i] = float(cell)
                except ValueError:
                    self.fail(i, column, "is not a number")
        finite = np.isfinite(values)
        if not np.all(finite):
            self.fail(int(np.argmax(~finite)), column, "is not a finite number")
        return values

    def nonzero_numbers(self, candidates: tuple[str, ...]) -> NDArray[np.float64] | None:
        """The first candidate column that exists and is not all zero, else None (absent)."""
        for column in candidates:
            if column in self.columns:
                values = self.numbers(column)
                if np.any(values != 0.0):
                    return values
        return None
