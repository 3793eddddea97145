"""Côté-Allard: the reader against ``numpy.fromfile`` on the published files, the stream
built from a session, the ``#cycles=`` selector, and truncated or corrupt files."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from orthosis.datasets.gesture_streams import CROSSFADE_SAMPLES
from orthosis.datasets.myoarmband import classe_index, load_myoarmband_session, read_myoarmband_dat
from orthosis.errors import InvalidInputError
from orthosis.studies.evaluation import load_recording
from tests.real_data import DATA, real_folder
from tests.unit.dataset_files import synthetic_myoarmband_folder, write_dat

MYOARMBAND = DATA / "myoarmband"


def session(relative: str) -> Path:
    return real_folder(MYOARMBAND / relative)


def run_lengths(labels: NDArray[np.int8]) -> list[int]:
    changes = np.flatnonzero(np.diff(labels)) + 1
    return [int(v) for v in labels[np.concatenate([[0], changes])]]


def test_classe_index() -> None:
    assert [classe_index(g, 0) for g in (0, 5, 6)] == [0, 5, 6]
    assert [classe_index(g, 3) for g in (0, 5, 6)] == [21, 26, 27]


# --- the published files ---------------------------------------------------------------


@pytest.mark.data
@pytest.mark.parametrize(
    "relative",
    ["Male0/training0/classe_0.dat", "Female1/Test0/classe_13.dat", "Male7/Test1/classe_26.dat"],
)
def test_reader_matches_numpy_fromfile(relative: str) -> None:
    path = session(str(Path(relative).parent)) / Path(relative).name
    values = read_myoarmband_dat(path)
    expected = np.fromfile(path, dtype="<i2").reshape(-1, 8)
    assert values.shape == expected.shape
    assert 990 <= values.shape[0] <= 1010  # about 5 s at 200 Hz
    np.testing.assert_array_equal(values, expected)


@pytest.mark.data
def test_session_stream_structure() -> None:
    folder = session("Male0/Test1")
    recording = load_myoarmband_session(folder, [0, 2], name="Male0/Test1#cycles=0,2")
    files = {
        i: np.fromfile(folder / f"classe_{i}.dat", dtype="<i2").reshape(-1, 8)
        for i in (0, 6, 5, 14, 20, 19)
    }
    rest, opened = files[0], files[6]
    n_samples = sum(len(v) for v in files.values()) - 7 * CROSSFADE_SAMPLES
    assert recording.n_ticks == (n_samples - 1) // 2 + 1
    assert recording.labels is not None
    assert run_lengths(recording.labels) == [0, 1, 0, 2, 0, 1, 0, 2]
    # Whole files are labelled: a hold loses half the overlap at each seam it touches.
    half = CROSSFADE_SAMPLES // 2
    first_open = len(opened) - 2 * half
    changes = np.flatnonzero(np.diff(recording.labels)) + 1
    assert changes[0] == pytest.approx((len(rest) // 2 - half) / 2, abs=1)
    assert changes[1] - changes[0] == pytest.approx(first_open / 2, abs=1)
    # Deep inside the first open hold the feature is that file's own MAV over 40 samples.
    start = len(rest) // 2 - CROSSFADE_SAMPLES  # stream sample where the open file begins
    tick = (start + 500) // 2
    j = 2 * tick - start
    np.testing.assert_allclose(
        recording.features[tick], np.abs(opened[j - 39 : j + 1].astype(float)).mean(axis=0)
    )


@pytest.mark.data
def test_cycles_selector_through_load_recording() -> None:
    folder = session("Female0/training0")
    recording = load_recording(f"{folder}#cycles=0")
    assert recording.name == "Female0/training0#cycles=0"
    assert recording.labels is not None
    assert run_lengths(recording.labels) == [0, 1, 0, 2]
    everything = load_recording(str(folder))
    assert everything.labels is not None
    assert run_lengths(everything.labels) == [0, 1, 0, 2] * 4


# --- small files written here ------------------------------------------------------------


def test_truncated_and_corrupt_files(tmp_path: Path) -> None:
    good = np.arange(80).reshape(10, 8) - 40
    odd = tmp_path / "classe_0.dat"
    odd.write_bytes(np.asarray(good, dtype="<i2").tobytes()[:-1])
    with pytest.raises(InvalidInputError, match=re.escape(f"{odd}: 159 bytes is not a whole")):
        read_myoarmband_dat(odd)
    partial = write_dat(tmp_path / "classe_5.dat", good.ravel()[:-3])
    with pytest.raises(
        InvalidInputError,
        match=re.escape(f"{partial}: 77 values is not a whole number of 8-channel samples"),
    ):
        read_myoarmband_dat(partial)
    loud = good.copy()
    loud[7, 2] = 200
    outside = write_dat(tmp_path / "classe_6.dat", loud)
    with pytest.raises(
        InvalidInputError,
        match=re.escape(f"{outside}: sample 7, channel 2: 200 is outside the raw EMG range"),
    ):
        read_myoarmband_dat(outside)
    empty = tmp_path / "classe_7.dat"
    empty.write_bytes(b"")
    with pytest.raises(InvalidInputError, match=re.escape(f"{empty}: empty file")):
        read_myoarmband_dat(empty)
    np.testing.assert_array_equal(read_myoarmband_dat(write_dat(tmp_path / "ok.dat", good)), good)


def test_session_errors_name_the_folder(tmp_path: Path) -> None:
    folder = synthetic_myoarmband_folder(tmp_path / "Test0", np.random.default_rng(9), 400)
    with pytest.raises(InvalidInputError, match=r"Test0: cycle 4 is not one of \[0, 1, 2, 3\]"):
        load_recording(f"{folder}#cycles=4")
    with pytest.raises(InvalidInputError, match="selector 'reps' does not apply"):
        load_recording(f"{folder}#reps=0")
    (folder / "classe_20.dat").unlink()
    with pytest.raises(
        InvalidInputError, match=re.escape("Test0: missing classe_20.dat (cycle 2)")
    ):
        load_recording(str(folder))
    recording = load_recording(f"{folder}#cycles=3,0")
    assert recording.labels is not None
    assert run_lengths(recording.labels) == [0, 1, 0, 2] * 2
