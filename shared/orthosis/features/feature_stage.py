"""The feature stage: EMG envelopes and the multi-rate sensor streams sampled onto the
100 Hz tick grid of sensor time, as a vectorised batch function (offline); its per-sample
streaming twin for the live standardiser is
``orthosis.features.feature_assembler.FeatureAssembler``, and the two agree bit for bit.

Tick rule
---------
- Ticks fall at ``T_k = k · 10 ms`` of sensor time; ``k`` is the tick index.
- EMG, the mandatory modality, drives the ticks: when an EMG sample of time ``t`` arrives,
  every tick not yet emitted with ``T ≤ t`` is emitted, in order, so ticks are consecutive.
- The first tick is the first grid time at which every present modality has a sample,
  ``max_m ceil(first time_m / 10 ms)``: no value is invented before a sensor has spoken.
- Each modality contributes its latest sample with time ``≤ T`` (zero-order hold).
  EMG ``"envelope"`` (the Myo's pre-processed values) passes through; EMG ``"raw"`` becomes
  the mean absolute value of the last ``envelope_window_samples`` raw samples with time
  ``≤ T`` (fewer at the start of the stream). Motor position passes through; joint angle
  and pressure become ``(held(T_k) − held(T_{k−1})) / 0.01 s``, 0 at the first tick.
- The vector holds the present modalities in the order e1..e8, motor, d_joint, d_pressure.

The streaming assembler equals the batch function when samples are pushed in sensor-time
order, a non-EMG sample before an EMG sample of the same time (as a replay does). Live, a
sample that arrives after EMG has passed its time only affects later ticks: an emitted tick
is never revised.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis.errors import InvalidInputError
from orthosis.recording import ALL_FEATURE_NAMES, EMG_FEATURE_NAMES

EmgKind = Literal["raw", "envelope"]
HeldModality = Literal["motor", "joint_angle", "pressure"]

EMG_CHANNELS = 8
RAW_EMG_RATE_HZ = 200.0
DEFAULT_ENVELOPE_WINDOW_S = 0.2
DEFAULT_ENVELOPE_WINDOW_SAMPLES = round(DEFAULT_ENVELOPE_WINDOW_S * RAW_EMG_RATE_HZ)  # 40
TICK_PERIOD_S = TICK_PERIOD_NS / 1e9

# Non-EMG modalities in feature order, with the feature each one yields.
_HELD_FEATURES: dict[HeldModality, str] = {
    "motor": "motor",
    "joint_angle": "d_joint",
    "pressure": "d_pressure",
}


class FeatureSpec(BaseModel):
    """Which modalities are present and how EMG is turned into features."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    emg_kind: EmgKind = "envelope"
    envelope_window_samples: int = Field(DEFAULT_ENVELOPE_WINDOW_SAMPLES, ge=1, le=100_000)
    motor: bool = False
    joint_angle: bool = False
    pressure: bool = False

    @property
    def held_modalities(self) -> tuple[HeldModality, ...]:
        """The present non-EMG modalities, in feature order."""
        return tuple(m for m in _HELD_FEATURES if getattr(self, m))

    @property
    def feature_names(self) -> tuple[str, ...]:
        present = {_HELD_FEATURES[m] for m in self.held_modalities}
        return EMG_FEATURE_NAMES + tuple(n for n in ALL_FEATURE_NAMES[8:] if n in present)


class FeatureTick(NamedTuple):
    """One emitted tick: index ``k``, sensor time ``k · 10 ms``, features (d,) float64."""

    tick_index: int
    tick_time_ns: int
    features: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class SampleStream:
    """A whole stream of one modality: ``times_ns`` (n,) integer sensor times and ``values``
    (n,) scalars or (n, 8) EMG frames."""

    times_ns: ArrayLike
    values: ArrayLike


def window_samples(window_s: float, sample_rate_hz: float) -> int:
    """Number of samples in a trailing window of ``window_s`` seconds, at least 1."""
    return max(1, round(window_s * sample_rate_hz))


def emg_envelope(
    raw: ArrayLike, window_samples: int = DEFAULT_ENVELOPE_WINDOW_SAMPLES
) -> NDArray[np.float64]:
    """Moving mean absolute value of raw EMG (n, c) → (n, c) over a trailing window.

    Row ``i`` is the mean of ``|raw[max(0, i − w + 1) .. i]|``. The sum runs oldest sample
    first with explicit adds (not a running sum like bottleneck's ``move_mean``) so that
    the streaming assembler, summing its window the same way, gets identical bits.
    """
    x = np.abs(np.asarray(raw, dtype=np.float64))
    if x.ndim != 2:
        raise InvalidInputError(f"emg: raw EMG must have shape (n, channels), got {x.shape}")
    if window_samples < 1:
        raise InvalidInputError(f"emg: envelope window {window_samples} must be >= 1 sample")
    n = x.shape[0]
    # Leading zeros stand for "no sample yet": 0.0 + 0.0 is exact, so they change no bits.
    width = min(window_samples, n)
    padded = np.concatenate([np.zeros((max(width - 1, 0), x.shape[1])), x])
    total = np.zeros_like(x)
    for offset in range(width):
        total += padded[offset : offset + n]
    counts = np.minimum(np.arange(1, n + 1), window_samples).astype(np.float64)
    result: NDArray[np.float64] = total / counts[:, None]
    return result


def tick_derivative(held: ArrayLike) -> NDArray[np.float64]:
    """Time derivative on consecutive ticks (n,) → (n,): 0 first, then Δvalue / 0.01 s."""
    values = np.asarray(held, dtype=np.float64)
    derivative = np.zeros_like(values)
    derivative[1:] = (values[1:] - values[:-1]) / TICK_PERIOD_S
    return derivative


def first_tick_at_or_after(time_ns: int) -> int:
    return -(-time_ns // TICK_PERIOD_NS)


def mean_abs_window(abs_rows: deque[NDArray[np.float64]]) -> NDArray[np.float64]:
    # Same adds in the same order as ``emg_envelope``: identical bits (tested).
    total = np.zeros(EMG_CHANNELS)
    for row in abs_rows:
        total += row
    result: NDArray[np.float64] = total / np.float64(len(abs_rows))
    return result


def assemble_features(
    spec: FeatureSpec,
    emg: SampleStream,
    *,
    motor: SampleStream | None = None,
    joint_angle: SampleStream | None = None,
    pressure: SampleStream | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Whole streams → ``(features (n_ticks, d) float64, tick_time_ns (n_ticks,) int64)``,
    by the tick rule of this module; a stream is given exactly when ``spec`` says
    its modality is present."""
    given = {"motor": motor, "joint_angle": joint_angle, "pressure": pressure}
    for name, stream in given.items():
        if getattr(spec, name) != (stream is not None):
            state = "present" if stream is not None else "absent"
            raise InvalidInputError(f"{name}: stream is {state}, but the feature spec disagrees")
    emg_times, emg_values = _checked_stream("emg", emg, EMG_CHANNELS, strictly_increasing=True)
    held = {
        m: _checked_stream(m, s, None, strictly_increasing=False)
        for m, s in given.items()
        if s is not None
    }
    all_times = [emg_times, *(times for times, _ in held.values())]
    empty = (np.empty((0, len(spec.feature_names))), np.empty(0, dtype=np.int64))
    if any(times.shape[0] == 0 for times in all_times):
        return empty
    first = max(first_tick_at_or_after(int(times[0])) for times in all_times)
    last = int(emg_times[-1]) // TICK_PERIOD_NS
    if last < first:
        return empty
    tick_times = np.arange(first, last + 1, dtype=np.int64) * TICK_PERIOD_NS

    if spec.emg_kind == "raw":
        emg_values = emg_envelope(emg_values, spec.envelope_window_samples)
    columns = [emg_values[np.searchsorted(emg_times, tick_times, side="right") - 1]]
    for modality in spec.held_modalities:
        times, values = held[modality]
        latest = values[np.searchsorted(times, tick_times, side="right") - 1]
        column = latest if modality == "motor" else tick_derivative(latest)
        columns.append(column[:, None])
    return np.hstack(columns), tick_times


def _checked_stream(
    modality: str, stream: SampleStream, width: int | None, *, strictly_increasing: bool
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    times = np.asarray(stream.times_ns)
    if times.ndim != 1 or (times.size and times.dtype.kind not in "iu"):
        raise InvalidInputError(
            f"{modality}: times_ns must be a 1-D integer array, got {times.dtype} {times.shape}"
        )
    values = np.asarray(stream.values, dtype=np.float64)
    expected = (times.shape[0],) if width is None else (times.shape[0], width)
    if values.shape != expected:
        raise InvalidInputError(f"{modality}: values shape {values.shape} != {expected}")
    if not np.all(np.isfinite(values)):
        index = int(np.argwhere(~np.isfinite(values))[0][0])
        raise InvalidInputError(f"{modality}: sample {index} holds a non-finite value")
    steps = np.diff(times)
    backwards = steps <= 0 if strictly_increasing else steps < 0
    if np.any(backwards):
        i = int(np.argmax(backwards)) + 1
        raise InvalidInputError(
            f"{modality}: sensor time {int(times[i])} ns at sample {i} does not advance past "
            f"{int(times[i - 1])} ns"
        )
    return times.astype(np.int64), values
