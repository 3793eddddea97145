"""Continuous labelled streams from recorded gesture holds: protocol order, smooth transitions
between holds, the 200 Hz raw EMG turned into envelopes on the 100 Hz tick grid.

Construction (the same for every gesture data set)
--------------------------------------------------
- Protocol order per repetition: relax, open, relax, close. The repetition's one rest
  recording is split at its middle sample; its first half comes before "open", its second
  half before "close", so no rest sample is used twice.
- Transitions: consecutive holds overlap by ``CROSSFADE_SAMPLES`` (0.2 s) with an
  equal-power cross-fade (``cos``/``sin`` weights). Raw EMG is zero-mean noise whose
  variance carries the activation, and two independent segments mixed with weights whose
  squares sum to 1 keep the expected variance, so the envelope ramps from one hold's level
  to the next instead of jumping (a linear fade would dip by up to 3 dB at its middle).
  0.2 s is in the range of a voluntary grasp's rise to plateau and equals the envelope
  window. In the overlap, each sample takes the label of the hold with the larger weight.
- Features: ``assemble_features`` with EMG kind "raw" over the whole stream (sample ``i`` at
  ``i · 5 ms``), so the 0.2 s mean-absolute-value window spans seams as it would on a
  device; tick ``k`` (``k · 10 ms``) holds sample ``2k``'s envelope and label.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from orthosis.errors import InvalidInputError
from orthosis.features.feature_stage import (
    EMG_CHANNELS,
    RAW_EMG_RATE_HZ,
    FeatureSpec,
    SampleStream,
    assemble_features,
    emg_envelope,
)
from orthosis.intents import Intent
from orthosis.recording import EMG_FEATURE_NAMES, Recording

RAW_SAMPLE_PERIOD_NS = round(1e9 / RAW_EMG_RATE_HZ)  # 5 ms
CROSSFADE_S = 0.2
CROSSFADE_SAMPLES = round(CROSSFADE_S * RAW_EMG_RATE_HZ)  # 40
RAW_FEATURE_SPEC = FeatureSpec(emg_kind="raw")
# Samples per 100 Hz tick; the tick grid and the 200 Hz samples coincide every 2nd sample.
SAMPLES_PER_TICK = 2
#: A raw Myo EMG value is a signed byte, whatever width a dataset stores it in.
INT8_RANGE = (-128, 127)


@dataclass(frozen=True, eq=False)
class Hold:
    """One recorded segment: ``raw`` (n, 8) float64 EMG at 200 Hz and ``labels`` (n,) int8
    intents per sample; ``source`` names the file it came from."""

    source: str
    raw: NDArray[np.float64]
    labels: NDArray[np.int8]

    def __post_init__(self) -> None:
        n = self.raw.shape[0]
        if self.raw.ndim != 2 or self.raw.shape[1] != EMG_CHANNELS or n == 0:
            raise InvalidInputError(f"{self.source}: raw EMG shape {self.raw.shape} != (n>0, 8)")
        if self.labels.shape != (n,):
            raise InvalidInputError(f"{self.source}: labels shape {self.labels.shape} != ({n},)")

    @classmethod
    def whole(cls, source: str, raw: NDArray[np.float64], intent: Intent) -> Hold:
        """Every sample of ``raw`` (n, 8) labelled ``intent``."""
        return cls(source, raw, np.full(raw.shape[0], int(intent), dtype=np.int8))

    def halves(self) -> tuple[Hold, Hold]:
        """The first and the second half (split at sample n // 2)."""
        middle = self.raw.shape[0] // 2
        if middle == 0:
            raise InvalidInputError(f"{self.source}: one sample cannot be split into halves")
        return (
            Hold(f"{self.source}[:{middle}]", self.raw[:middle], self.labels[:middle]),
            Hold(f"{self.source}[{middle}:]", self.raw[middle:], self.labels[middle:]),
        )


@dataclass(frozen=True, eq=False)
class Repetition:
    """The three recordings of one repetition (or cycle) of the relax / open / close set."""

    rest: Hold
    open: Hold
    close: Hold


def first_outside_raw_range(values: NDArray[np.integer[Any]]) -> tuple[int, int] | None:
    """(row, column) of the first value of ``values`` (n, 8) outside ``INT8_RANGE``, or None
    when every value is a raw EMG value; the readers name that place in their error."""
    low, high = INT8_RANGE
    outside = np.argwhere((values < low) | (values > high))
    if outside.size == 0:
        return None
    row, column = (int(index) for index in outside[0])
    return row, column


def protocol_holds(repetitions: Sequence[Repetition]) -> list[Hold]:
    """Holds in protocol order: per repetition rest (1st half), open, rest (2nd half), close."""
    holds: list[Hold] = []
    for repetition in repetitions:
        before_open, before_close = repetition.rest.halves()
        holds += [before_open, repetition.open, before_close, repetition.close]
    return holds


def crossfade(holds: Sequence[Hold], overlap: int = CROSSFADE_SAMPLES) -> Hold:
    """Concatenate ``holds`` with an equal-power cross-fade of ``overlap`` samples at each
    seam (shortened where a hold is too short): (Σnᵢ − seams·overlap, 8) samples."""
    if not holds:
        raise InvalidInputError("a stream needs at least one hold")
    raw_pieces: list[NDArray[np.float64]] = []
    label_pieces: list[NDArray[np.int8]] = []
    # ``tail`` is the end of the previous hold, still waiting for the next seam.
    tail_raw, tail_labels = holds[0].raw, holds[0].labels
    for hold in holds[1:]:
        width = min(overlap, tail_raw.shape[0], hold.raw.shape[0])
        if width == 0:  # the previous hold was used up entirely by its own first seam
            raw_pieces.append(tail_raw)
            label_pieces.append(tail_labels)
            tail_raw, tail_labels = hold.raw, hold.labels
            continue
        keep = tail_raw.shape[0] - width
        raw_pieces.append(tail_raw[:keep])
        label_pieces.append(tail_labels[:keep])
        # Quarter-circle weights at sample centres: cos² + sin² = 1 at every sample.
        angle = (np.arange(width) + 0.5) / width * (np.pi / 2)
        fade_out, fade_in = np.cos(angle), np.sin(angle)
        raw_pieces.append(tail_raw[keep:] * fade_out[:, None] + hold.raw[:width] * fade_in[:, None])
        label_pieces.append(np.where(fade_in > fade_out, hold.labels[:width], tail_labels[keep:]))
        tail_raw, tail_labels = hold.raw[width:], hold.labels[width:]
    raw_pieces.append(tail_raw)
    label_pieces.append(tail_labels)
    labels = np.concatenate(label_pieces).astype(np.int8)
    source = f"{len(holds)} holds from {holds[0].source}"
    return Hold(source, np.concatenate(raw_pieces), labels)


def stream_recording(name: str, holds: Sequence[Hold]) -> Recording:
    """Holds (in the order given) → a labelled ``Recording`` of e1..e8 envelopes at 100 Hz."""
    joined = crossfade(holds)
    times = np.arange(joined.raw.shape[0], dtype=np.int64) * RAW_SAMPLE_PERIOD_NS
    features, tick_times = assemble_features(RAW_FEATURE_SPEC, SampleStream(times, joined.raw))
    labels = joined.labels[(tick_times // RAW_SAMPLE_PERIOD_NS).astype(np.int64)]
    return Recording(
        name=name,
        tick_time_ns=tick_times,
        features=features,
        feature_names=EMG_FEATURE_NAMES,
        labels=labels,
    )


def activation(raw: NDArray[np.float64]) -> NDArray[np.float64]:
    """Channel-mean envelope (n,) of raw EMG (n, 8): the feature stage's MAV, averaged."""
    result: NDArray[np.float64] = emg_envelope(raw).mean(axis=1)
    return result


def active_span(
    level: NDArray[np.float64], threshold: float, *, max_gap: int
) -> tuple[int, int] | None:
    """The longest run ``[start, stop)`` of samples with ``level`` (n,) above ``threshold``,
    after closing gaps of at most ``max_gap`` samples; None if no sample exceeds it."""
    above = level > threshold
    if not np.any(above):
        return None
    indices = np.flatnonzero(above)
    # Runs of above-threshold samples separated by more than max_gap samples below it.
    breaks = np.flatnonzero(np.diff(indices) > max_gap + 1)
    starts = np.concatenate([[indices[0]], indices[breaks + 1]])
    ends = np.concatenate([indices[breaks], [indices[-1]]]) + 1
    longest = int(np.argmax(ends - starts))
    return int(starts[longest]), int(ends[longest])
