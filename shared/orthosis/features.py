"""The feature stage: EMG envelopes and the alignment of multi-rate sensor streams onto the
100 Hz tick grid of sensor time, as a vectorised batch function (offline) and a per-sample
streaming assembler (live) that agree bit for bit.

Alignment rule
--------------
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
from itertools import pairwise
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from orthosis.algorithm_config import TICK_PERIOD_NS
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


def _first_tick_at_or_after(time_ns: int) -> int:
    return -(-time_ns // TICK_PERIOD_NS)


def _mean_abs_window(abs_rows: deque[NDArray[np.float64]]) -> NDArray[np.float64]:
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
    by the alignment rule of this module; a stream is given exactly when ``spec`` says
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
    first = max(_first_tick_at_or_after(int(times[0])) for times in all_times)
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


class _HeldStream:
    """Zero-order-hold state of one non-EMG modality.

    ``samples`` holds the sample in force at the last emitted tick first, then those not yet
    used; of the samples first visible at the same tick only the latest can ever be held,
    so a push replaces an earlier one of its tick interval, which bounds the buffer.
    """

    def __init__(self) -> None:
        self.first_time_ns: int | None = None
        self.last_time_ns: int | None = None
        self.samples: deque[tuple[int, float]] = deque()
        self.previous_tick_value: float | None = None

    def push(self, time_ns: int, value: float) -> None:
        bucket = _first_tick_at_or_after(time_ns)
        if self.samples and _first_tick_at_or_after(self.samples[-1][0]) == bucket:
            self.samples.pop()
        self.samples.append((time_ns, value))
        if self.first_time_ns is None:
            self.first_time_ns = time_ns
        self.last_time_ns = time_ns

    def value_at(self, tick_time_ns: int) -> float:
        while len(self.samples) >= 2 and self.samples[1][0] <= tick_time_ns:
            self.samples.popleft()
        return self.samples[0][1]


class FeatureAssembler:
    """Per-sample streaming form of ``assemble_features`` for one device.

    Every push validates first and changes nothing on rejection. ``to_dict`` / ``from_dict``
    carry the whole state as JSON so that a restarted service resumes where it stopped.
    """

    def __init__(self, spec: FeatureSpec) -> None:
        self.spec = spec
        self._emg_first_time_ns: int | None = None
        self._emg_last_time_ns: int | None = None
        # "envelope": the latest frame; "raw": |frame| of the last window of samples.
        maxlen = spec.envelope_window_samples if spec.emg_kind == "raw" else 1
        self._emg_rows: deque[NDArray[np.float64]] = deque(maxlen=maxlen)
        self._next_tick_index: int | None = None  # unknown until every modality has spoken
        self._held = {m: _HeldStream() for m in spec.held_modalities}

    def push_emg(self, time_ns: int, values: ArrayLike) -> list[FeatureTick]:
        """Take one EMG frame (8,) and return the ticks it completes, oldest first."""
        time = _as_time("emg", time_ns)
        frame = _as_vector("emg", values, EMG_CHANNELS)
        previous_time = self._emg_last_time_ns
        if previous_time is not None and time <= previous_time:
            raise InvalidInputError(
                f"emg: sensor time {time} ns does not advance past the previous {previous_time} ns"
            )
        before = self._emg_feature() if self._emg_rows else None
        self._emg_rows.append(np.abs(frame) if self.spec.emg_kind == "raw" else frame)
        if self._emg_first_time_ns is None:
            self._emg_first_time_ns = time
        self._emg_last_time_ns = time
        if self._next_tick_index is None:
            self._next_tick_index = self._first_tick_index(previous_time)
            if self._next_tick_index is None:
                return []
        after = self._emg_feature()
        ticks: list[FeatureTick] = []
        # Invariant: the next tick lies after the previous EMG sample, so a tick before
        # ``time`` holds ``before`` and a tick exactly at ``time`` holds ``after``.
        for index in range(self._next_tick_index, time // TICK_PERIOD_NS + 1):
            tick_time = index * TICK_PERIOD_NS
            emg = after if tick_time == time or before is None else before
            ticks.append(FeatureTick(index, tick_time, self._tick_vector(tick_time, emg)))
            self._next_tick_index = index + 1
        return ticks

    def push_motor(self, time_ns: int, value: float) -> None:
        self._push_held("motor", time_ns, value)

    def push_joint_angle(self, time_ns: int, value: float) -> None:
        self._push_held("joint_angle", time_ns, value)

    def push_pressure(self, time_ns: int, value: float) -> None:
        self._push_held("pressure", time_ns, value)

    def _push_held(self, modality: HeldModality, time_ns: int, value: float) -> None:
        stream = self._held.get(modality)
        if stream is None:
            raise InvalidInputError(f"{modality}: not a modality of this feature assembler")
        time = _as_time(modality, time_ns)
        scalar = _as_scalar(modality, value)
        if stream.last_time_ns is not None and time < stream.last_time_ns:
            raise InvalidInputError(
                f"{modality}: sensor time {time} ns goes back before {stream.last_time_ns} ns"
            )
        stream.push(time, scalar)

    def _first_tick_index(self, previous_emg_time: int | None) -> int | None:
        firsts = [self._emg_first_time_ns, *(s.first_time_ns for s in self._held.values())]
        known = [t for t in firsts if t is not None]
        if len(known) < len(firsts):
            return None
        first = max(_first_tick_at_or_after(t) for t in known)
        # Ticks up to the previous EMG sample were due then; streaming never emits them late.
        if previous_emg_time is not None:
            first = max(first, previous_emg_time // TICK_PERIOD_NS + 1)
        return first

    def _emg_feature(self) -> NDArray[np.float64]:
        if self.spec.emg_kind == "raw":
            return _mean_abs_window(self._emg_rows)
        return self._emg_rows[-1]

    def _tick_vector(self, tick_time_ns: int, emg: NDArray[np.float64]) -> NDArray[np.float64]:
        held: list[float] = []
        for modality, stream in self._held.items():
            value = stream.value_at(tick_time_ns)
            if modality == "motor":
                held.append(value)
            else:
                previous = stream.previous_tick_value
                held.append(0.0 if previous is None else (value - previous) / TICK_PERIOD_S)
                stream.previous_tick_value = value
        return np.concatenate([emg, np.array(held, dtype=np.float64)])

    def to_dict(self) -> dict[str, Any]:
        """The whole state as a JSON-able document (floats round-trip exactly)."""
        return _AssemblerState(
            spec=self.spec,
            emg_first_time_ns=self._emg_first_time_ns,
            emg_last_time_ns=self._emg_last_time_ns,
            emg_rows=[row.tolist() for row in self._emg_rows],
            next_tick_index=self._next_tick_index,
            held={
                m: _HeldState(
                    first_time_ns=s.first_time_ns,
                    last_time_ns=s.last_time_ns,
                    sample_times_ns=[t for t, _ in s.samples],
                    sample_values=[v for _, v in s.samples],
                    previous_tick_value=s.previous_tick_value,
                )
                for m, s in self._held.items()
            },
        ).model_dump(mode="json")

    @classmethod
    def from_dict(cls, document: Any) -> FeatureAssembler:
        """Inverse of ``to_dict``; raises ``InvalidInputError`` naming the offending field."""
        try:
            state = _AssemblerState.model_validate(document)
        except ValidationError as error:
            first = error.errors()[0]
            where = ".".join(str(part) for part in first["loc"])
            raise InvalidInputError(
                f"feature assembler state field {where!r}: {first['msg']}"
            ) from None
        state.check_consistent()
        assembler = cls(state.spec)
        assembler._emg_first_time_ns = state.emg_first_time_ns
        assembler._emg_last_time_ns = state.emg_last_time_ns
        assembler._emg_rows.extend(np.array(row, dtype=np.float64) for row in state.emg_rows)
        assembler._next_tick_index = state.next_tick_index
        for modality, held in state.held.items():
            stream = assembler._held[modality]
            stream.first_time_ns = held.first_time_ns
            stream.last_time_ns = held.last_time_ns
            stream.samples.extend(zip(held.sample_times_ns, held.sample_values, strict=True))
            stream.previous_tick_value = held.previous_tick_value
        return assembler


class _HeldState(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    first_time_ns: int | None
    last_time_ns: int | None
    sample_times_ns: list[int]
    sample_values: list[float]
    previous_tick_value: float | None


class _AssemblerState(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    version: Literal[1] = 1
    spec: FeatureSpec
    emg_first_time_ns: int | None
    emg_last_time_ns: int | None
    emg_rows: list[list[float]]
    next_tick_index: int | None
    held: dict[HeldModality, _HeldState]

    def check_consistent(self) -> None:
        def fail(field: str, problem: str) -> None:
            raise InvalidInputError(f"feature assembler state field {field!r}: {problem}")

        if set(self.held) != set(self.spec.held_modalities):
            fail("held", f"modalities {sorted(self.held)} do not match the spec")
        max_rows = self.spec.envelope_window_samples if self.spec.emg_kind == "raw" else 1
        if len(self.emg_rows) > max_rows or any(len(r) != EMG_CHANNELS for r in self.emg_rows):
            fail("emg_rows", f"expected at most {max_rows} rows of {EMG_CHANNELS} values")
        if (self.emg_last_time_ns is None) != (not self.emg_rows):
            fail("emg_rows", "must be empty exactly when no EMG sample was seen")
        for modality, held in self.held.items():
            times = held.sample_times_ns
            if len(times) != len(held.sample_values):
                fail(f"held.{modality}.sample_values", "length differs from sample_times_ns")
            if any(b < a for a, b in pairwise(times)):
                fail(f"held.{modality}.sample_times_ns", "times go backwards")
            if (held.last_time_ns is None) != (not times):
                fail(f"held.{modality}.sample_times_ns", "empty exactly when no sample was seen")


def _as_time(modality: str, time_ns: object) -> int:
    # bool is an int subclass and a float can carry a fraction of a nanosecond: both are bugs.
    if isinstance(time_ns, bool) or not isinstance(time_ns, int | np.integer):
        raise InvalidInputError(
            f"{modality}: sensor time {time_ns!r} is not an integer number of nanoseconds"
        )
    return int(time_ns)


def _as_vector(modality: str, values: ArrayLike, width: int) -> NDArray[np.float64]:
    try:
        vector = np.array(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{modality}: {values!r} is not a vector of numbers") from None
    if vector.shape != (width,):
        raise InvalidInputError(
            f"{modality}: expected {width} values, got shape {vector.shape}: {values!r}"
        )
    if not np.all(np.isfinite(vector)):
        channel = int(np.argmax(~np.isfinite(vector)))
        raise InvalidInputError(
            f"{modality}: channel {channel} value {vector[channel]} is not finite"
        )
    return vector


def _as_scalar(modality: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise InvalidInputError(f"{modality}: value {value!r} is not a number")
    scalar = float(value)
    if not np.isfinite(scalar):
        raise InvalidInputError(f"{modality}: value {scalar} is not finite")
    return scalar
