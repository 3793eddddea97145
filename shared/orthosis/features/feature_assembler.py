"""The per-sample streaming form of the feature stage for the live standardiser: a
``FeatureAssembler`` per device whose state is explicit and JSON-serialisable, equal bit for
bit to ``orthosis.features.feature_stage.assemble_features`` (the tick rule is in that
module)."""

from __future__ import annotations

from collections import deque
from itertools import pairwise
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, ValidationError

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis.errors import InvalidInputError
from orthosis.features.feature_stage import (
    EMG_CHANNELS,
    TICK_PERIOD_S,
    FeatureSpec,
    FeatureTick,
    HeldModality,
    first_tick_at_or_after,
    mean_abs_window,
)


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
        bucket = first_tick_at_or_after(time_ns)
        if self.samples and first_tick_at_or_after(self.samples[-1][0]) == bucket:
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
        first = max(first_tick_at_or_after(t) for t in known)
        # Ticks up to the previous EMG sample were due then; streaming never emits them late.
        if previous_emg_time is not None:
            first = max(first, previous_emg_time // TICK_PERIOD_NS + 1)
        return first

    def _emg_feature(self) -> NDArray[np.float64]:
        if self.spec.emg_kind == "raw":
            return mean_abs_window(self._emg_rows)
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
