"""Small files in the real datasets' formats, written into a test's tmp_path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from orthosis.datasets.myoarmband import classe_index


def write_dat(path: Path, values: NDArray[np.int64]) -> Path:
    """A Côté-Allard ``.dat`` file: the values as little-endian int16, channels interleaved."""
    path.write_bytes(np.asarray(values, dtype="<i2").tobytes())
    return path


def synthetic_myoarmband_folder(folder: Path, rng: np.random.Generator, samples: int) -> Path:
    """A session folder of four cycles with separable holds of ``samples`` frames each:
    neutral noise, open on channels 0-3, close on channels 4-7."""
    folder.mkdir(parents=True)
    for cycle in range(4):
        for gesture in (0, 5, 6):
            values = rng.normal(0.0, 2.0, (samples, 8))
            if gesture:
                channels = slice(0, 4) if gesture == 6 else slice(4, 8)
                values[:, channels] = rng.normal(0.0, 30.0, (samples, 4))
            clipped = np.clip(np.round(values), -128, 127).astype(np.int64)
            write_dat(folder / f"classe_{classe_index(gesture, cycle)}.dat", clipped)
    return folder
