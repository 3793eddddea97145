"""Reader of Côté-Allard's MyoArmbandDataset session folders (GitHub
``UlysseCoteAllard/MyoArmbandDataset``, ``EvaluationDataset/``; IEEE TNSRE 27(4), 2019): raw
200 Hz Myo EMG as little-endian int16, 8 channels interleaved, into labelled streams.

``classe_<i>.dat`` holds gesture ``i mod 7`` of cycle ``i // 7`` (cycles 0–3). Unlike
MyoDisCo, each file is a 5 s *held* gesture, so the whole file carries the gesture's label
(the ramps between holds come from ``gesture_streams``' cross-fade). Measured over all 240
open / close files here, in 0.5 s blocks: the channel-mean |EMG| stays above the cycle's
neutral level in every block (lowest 1.03×, Male5), with a median of 6× the neutral level;
it falls by more than half from the first to the last block in 7 % of the files. MyoDisCo's
3× energy rule would call much of a weak but deliberate hold relax (Female0's holds have a
median of 2.4×), which is why it is not applied here.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from orthosis.datasets.gesture_streams import (
    INT8_RANGE,
    Hold,
    Repetition,
    first_outside_raw_range,
    protocol_holds,
    stream_recording,
)
from orthosis.errors import InvalidInputError
from orthosis.features.feature_stage import EMG_CHANNELS
from orthosis.intents import Intent
from orthosis.recording import Recording

NEUTRAL_GESTURE = 0
CLOSE_GESTURE = 5
OPEN_GESTURE = 6
GESTURES_PER_CYCLE = 7
CYCLES = (0, 1, 2, 3)
_BYTES_PER_VALUE = 2


def classe_index(gesture: int, cycle: int) -> int:
    """The file number ``i`` of ``classe_<i>.dat`` for a gesture in a cycle."""
    return gesture + GESTURES_PER_CYCLE * cycle


def read_myoarmband_dat(path: str | os.PathLike[str]) -> NDArray[np.int16]:
    """One file's raw EMG (n, 8) int16; ``InvalidInputError`` names the file and what is
    wrong (a truncated sample, a value outside the int8 range the armband produces)."""
    file = Path(path)
    data = file.read_bytes()
    if not data:
        raise InvalidInputError(f"{file}: empty file, expected int16 samples of 8 channels")
    if len(data) % _BYTES_PER_VALUE:
        raise InvalidInputError(
            f"{file}: {len(data)} bytes is not a whole number of int16 values (truncated?)"
        )
    values = np.frombuffer(data, dtype="<i2")
    if values.size % EMG_CHANNELS:
        raise InvalidInputError(
            f"{file}: {values.size} values is not a whole number of {EMG_CHANNELS}-channel "
            f"samples ({values.size % EMG_CHANNELS} left over; truncated?)"
        )
    frames = values.reshape(-1, EMG_CHANNELS)
    if (outside := first_outside_raw_range(frames)) is not None:
        sample, channel = outside
        raise InvalidInputError(
            f"{file}: sample {sample}, channel {channel}: {int(frames[sample, channel])} is "
            f"outside the raw EMG range {INT8_RANGE[0]}..{INT8_RANGE[1]}"
        )
    return frames.astype(np.int16)


def is_myoarmband_session(directory: Path) -> bool:
    """Whether ``directory`` holds Côté-Allard files (``classe_<i>.dat``)."""
    return directory.is_dir() and any(directory.glob("classe_*.dat"))


def cycle_repetition(directory: Path, cycle: int) -> Repetition:
    """The neutral, open and close holds of one cycle, each labelled throughout."""
    if cycle not in CYCLES:
        raise InvalidInputError(f"{directory}: cycle {cycle} is not one of {list(CYCLES)}")

    def hold(gesture: int, intent: Intent) -> Hold:
        path = directory / f"classe_{classe_index(gesture, cycle)}.dat"
        if not path.is_file():
            raise InvalidInputError(f"{directory}: missing {path.name} (cycle {cycle})")
        return Hold.whole(str(path), read_myoarmband_dat(path).astype(np.float64), intent)

    return Repetition(
        rest=hold(NEUTRAL_GESTURE, Intent.RELAX),
        open=hold(OPEN_GESTURE, Intent.OPEN),
        close=hold(CLOSE_GESTURE, Intent.CLOSE),
    )


def load_myoarmband_session(
    directory: str | os.PathLike[str], cycles: Sequence[int] | None = None, *, name: str
) -> Recording:
    """The cycles ``cycles`` (all four if None) of one session folder (``training0``,
    ``Test0``, ``Test1``), in the order given, as one labelled stream named ``name``."""
    return stream_recording(name, myoarmband_session_holds(directory, cycles))


def myoarmband_session_holds(
    directory: str | os.PathLike[str], cycles: Sequence[int] | None = None
) -> list[Hold]:
    """The holds of ``load_myoarmband_session`` in protocol order, before they are joined."""
    folder = Path(directory)
    chosen = CYCLES if cycles is None else tuple(cycles)
    return protocol_holds([cycle_repetition(folder, c) for c in chosen])
