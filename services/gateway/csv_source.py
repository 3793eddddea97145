"""A lab CSV session log (``orthosis.datasets.roam_csv``) as a sensor source: row ``i`` is
the 100 Hz tick at ``i · 10 ms``; EMG (kind envelope), motor position, joint angle and
pressure when the file has them, and the ``gt`` labels."""

from __future__ import annotations

import csv
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis.datasets.roam_csv import (
    JOINT_ANGLE_COLUMNS,
    PRESSURE_COLUMNS,
    load_roam_csv,
)
from orthosis.intents import Intent
from orthosis.recording import EMG_FEATURE_NAMES
from orthosis.wire.keys import Modality
from orthosis_services.gateway.sources import (
    EmgReading,
    LabelReading,
    Reading,
    ScalarReading,
    SourceReport,
)


def _first_nonzero_column(path: Path, candidates: tuple[str, ...]) -> NDArray[np.float64] | None:
    """The loader's rule: the first candidate column that exists and is not all zero. Run
    only after ``load_roam_csv`` accepted the file, so every cell is a finite number."""
    with path.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    for column in candidates:
        if rows and column in rows[0]:
            values = np.array([float(row[column]) for row in rows], dtype=np.float64)
            if np.any(values != 0.0):
                return values
    return None


class CsvSource:
    """One recording, validated in full before anything is published (a bad file is refused
    at start-up with the loader's message naming file, row and column)."""

    live = False

    def __init__(self, path: Path) -> None:
        recording = load_roam_csv(path)  # validates, and gives EMG, motor and labels
        assert recording.labels is not None  # the lab's logs always carry ``gt``
        names = recording.feature_names
        self._emg = recording.features[:, [names.index(n) for n in EMG_FEATURE_NAMES]]
        self._labels = recording.labels
        self._scalars: list[tuple[Modality, NDArray[np.float64]]] = []
        if "motor" in names:
            self._scalars.append((Modality.MOTOR, recording.features[:, names.index("motor")]))
        # The recording holds derivatives; the wire carries the sensors' own values.
        for modality, feature, candidates in (
            (Modality.IMU, "d_joint", JOINT_ANGLE_COLUMNS),
            (Modality.PRESSURE, "d_pressure", PRESSURE_COLUMNS),
        ):
            if feature in names:
                values = _first_nonzero_column(path, candidates)
                assert values is not None  # the loader found the same column
                self._scalars.append((modality, values))
        self.modalities = (Modality.EMG, *(m for m, _ in self._scalars))
        self.n_rows = recording.n_ticks
        present = ", ".join(modality.value for modality in self.modalities)
        self.description = f"CSV recording {path} ({self.n_rows} rows: {present}, labels)"

    def readings(self, stop: threading.Event, report: SourceReport) -> Iterator[Reading]:
        emg = self._emg.tolist()
        scalars = [(modality, values.tolist()) for modality, values in self._scalars]
        labels = self._labels.tolist()
        for row in range(self.n_rows):
            if stop.is_set():
                return
            time_ns = row * TICK_PERIOD_NS
            for modality, values in scalars:
                yield ScalarReading(time_ns, modality, values[row])
            yield LabelReading(time_ns, Intent(labels[row]))
            yield EmgReading(time_ns, "envelope", tuple(emg[row]))

    def close(self) -> None:
        """Nothing to release: the file was read at start-up."""
