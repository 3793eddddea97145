"""The feature stage: envelopes, the tick rule on hand-computed streams, and the
streaming assembler agreeing exactly with the batch function."""

from __future__ import annotations

import json
from typing import Any

import bottleneck as bn
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from orthosis.errors import InvalidInputError
from orthosis.features.feature_assembler import FeatureAssembler
from orthosis.features.feature_stage import (
    DEFAULT_ENVELOPE_WINDOW_SAMPLES,
    FeatureSpec,
    SampleStream,
    assemble_features,
    emg_envelope,
    tick_derivative,
    window_samples,
)

MS = 1_000_000
CHANNEL_OFFSET = np.arange(8, dtype=np.float64)
Streams = dict[str, tuple[list[int], list[Any]]]


def run_streaming(
    spec: FeatureSpec, streams: Streams, *, restart_after: int | None = None
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Push every sample in sensor-time order, non-EMG before EMG at equal times; optionally
    serialise the assembler through JSON after ``restart_after`` pushes and carry on."""
    events: list[tuple[int, int, str, Any]] = []
    for modality, (times, values) in streams.items():
        rank = 1 if modality == "emg" else 0
        events.extend((t, rank, modality, v) for t, v in zip(times, values, strict=True))
    events.sort(key=lambda event: (event[0], event[1]))  # stable: keeps per-stream order

    assembler = FeatureAssembler(spec)
    rows: list[NDArray[np.float64]] = []
    tick_times: list[int] = []
    for count, (time, _, modality, value) in enumerate(events):
        if count == restart_after:
            assembler = FeatureAssembler.from_dict(json.loads(json.dumps(assembler.to_dict())))
        if modality == "emg":
            for tick in assembler.push_emg(time, value):
                assert tick.tick_time_ns == tick.tick_index * 10 * MS
                rows.append(tick.features)
                tick_times.append(tick.tick_time_ns)
        else:
            getattr(assembler, f"push_{modality}")(time, value)
    width = len(spec.feature_names)
    features = np.array(rows, dtype=np.float64).reshape(len(rows), width)
    return features, np.array(tick_times, dtype=np.int64)


def run_batch(spec: FeatureSpec, streams: Streams) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    def stream(modality: str) -> SampleStream | None:
        if modality not in streams:
            return None
        times, values = streams[modality]
        return SampleStream(np.array(times, dtype=np.int64), np.array(values, dtype=np.float64))

    emg = stream("emg")
    assert emg is not None
    return assemble_features(
        spec, emg, motor=stream("motor"), joint_angle=stream("joint_angle"),
        pressure=stream("pressure"),
    )  # fmt: skip


IMPLEMENTATIONS = [pytest.param(run_streaming, id="streaming"), pytest.param(run_batch, id="batch")]


# --- envelope and derivative -------------------------------------------------------------


@pytest.mark.parametrize(
    ("window", "expected"),
    [(1, [1.0, 3.0, 2.0, 4.0]), (2, [1.0, 2.0, 2.5, 3.0]), (3, [1.0, 2.0, 2.0, 3.0]),
     (10, [1.0, 2.0, 2.0, 2.5])],
)  # fmt: skip
def test_envelope_is_trailing_mean_absolute_value(window: int, expected: list[float]) -> None:
    raw = np.array([[1.0], [-3.0], [2.0], [-4.0]])
    np.testing.assert_allclose(emg_envelope(raw, window), np.array(expected)[:, None])


def test_envelope_does_not_mutate_its_input() -> None:
    raw = np.array([[-1.0, 2.0], [3.0, -4.0]])
    copy = raw.copy()
    emg_envelope(raw, 2)
    np.testing.assert_array_equal(raw, copy)


@settings(max_examples=50, deadline=None)
@given(
    raw=st.lists(st.lists(st.integers(-128, 127), min_size=8, max_size=8), min_size=1, max_size=60),
    window=st.integers(1, 50),
)
def test_envelope_matches_bottleneck_moving_mean(raw: list[list[int]], window: int) -> None:
    x = np.array(raw, dtype=np.float64)
    # bottleneck wants window <= n; a longer window sees no more samples than one of n.
    reference = bn.move_mean(np.abs(x), min(window, len(x)), min_count=1, axis=0)
    np.testing.assert_allclose(emg_envelope(x, window), reference, rtol=1e-12, atol=1e-12)


def test_default_window_is_0_2_s_of_200_hz_emg() -> None:
    assert DEFAULT_ENVELOPE_WINDOW_SAMPLES == 40
    assert window_samples(0.2, 200.0) == 40
    assert window_samples(0.001, 200.0) == 1


def test_tick_derivative_is_difference_over_10_ms() -> None:
    np.testing.assert_allclose(tick_derivative([1.0, 1.5, 1.5, 0.5]), [0.0, 50.0, 0.0, -100.0])


# --- the tick rule, by hand -----------------------------------------------------------


def test_feature_names_follow_paper_order() -> None:
    spec = FeatureSpec(pressure=True, motor=True)
    assert spec.feature_names == (*(f"e{i}" for i in range(1, 9)), "motor", "d_pressure")


@pytest.mark.parametrize("run", IMPLEMENTATIONS)
def test_envelope_emg_with_every_modality(run: Any) -> None:
    spec = FeatureSpec(emg_kind="envelope", motor=True, joint_angle=True, pressure=True)
    streams: Streams = {
        "emg": ([0, 20 * MS, 40 * MS], [1.0 + CHANNEL_OFFSET, 2.0 + CHANNEL_OFFSET,
                                        3.0 + CHANNEL_OFFSET]),
        "motor": ([5 * MS, 25 * MS], [100.0, 200.0]),
        "joint_angle": ([0, 10 * MS, 25 * MS], [0.0, 0.5, 2.0]),
        # 30 and 35 ms fall in the same tick interval: only the later can be held.
        "pressure": ([10 * MS, 30 * MS, 35 * MS], [1.0, 1.5, 4.0]),
    }  # fmt: skip
    features, tick_times = run(spec, streams)
    # The motor speaks first at 5 ms, so the first tick is 10 ms; EMG's last sample is 40 ms.
    np.testing.assert_array_equal(tick_times, [10 * MS, 20 * MS, 30 * MS, 40 * MS])
    emg = np.array([1.0, 2.0, 2.0, 3.0])[:, None] + CHANNEL_OFFSET
    motor = [100.0, 100.0, 200.0, 200.0]
    d_joint = [0.0, 0.0, (2.0 - 0.5) / 0.01, 0.0]  # held 0.5, 0.5, 2.0, 2.0
    d_pressure = [0.0, 0.0, (1.5 - 1.0) / 0.01, (4.0 - 1.5) / 0.01]  # held 1, 1, 1.5, 4
    expected = np.column_stack([emg, motor, d_joint, d_pressure])
    np.testing.assert_allclose(features, expected, rtol=1e-12)


@pytest.mark.parametrize("run", IMPLEMENTATIONS)
def test_raw_emg_envelope_over_samples_up_to_each_tick(run: Any) -> None:
    spec = FeatureSpec(emg_kind="raw", envelope_window_samples=2)
    times = [0, 5 * MS, 10 * MS, 15 * MS, 20 * MS, 24 * MS]
    signs = [-1.0, 3.0, -5.0, 7.0, 0.0, 9.0]
    streams: Streams = {"emg": (times, [s * (CHANNEL_OFFSET + 1) for s in signs])}
    features, tick_times = run(spec, streams)
    np.testing.assert_array_equal(tick_times, [0, 10 * MS, 20 * MS])
    # |raw| 1, 3, 5, 7, 0: windows {0 ms}, {5, 10 ms}, {15, 20 ms}; the 24 ms sample is late.
    expected = np.array([1.0, (3.0 + 5.0) / 2, (7.0 + 0.0) / 2])[:, None] * (CHANNEL_OFFSET + 1)
    np.testing.assert_allclose(features, expected, rtol=1e-12)


@pytest.mark.parametrize("run", IMPLEMENTATIONS)
def test_no_ticks_before_every_modality_has_a_sample(run: Any) -> None:
    spec = FeatureSpec(motor=True)
    emg_times = [0, 10 * MS, 20 * MS]
    streams: Streams = {
        "emg": (emg_times, [CHANNEL_OFFSET] * 3),
        "motor": ([25 * MS], [7.0]),
    }
    features, tick_times = run(spec, streams)
    assert features.shape == (0, 9)
    assert tick_times.shape == (0,)


def test_late_sample_only_affects_later_ticks() -> None:
    assembler = FeatureAssembler(FeatureSpec(motor=True))
    assembler.push_motor(0, 1.0)
    first = assembler.push_emg(0, CHANNEL_OFFSET) + assembler.push_emg(10 * MS, CHANNEL_OFFSET)
    assert [tick.features[8] for tick in first] == [1.0, 1.0]
    assembler.push_motor(5 * MS, 2.0)  # arrives after EMG passed 5 ms
    (later,) = assembler.push_emg(20 * MS, CHANNEL_OFFSET)
    assert (later.tick_index, later.features[8]) == (2, 2.0)


def test_streaming_never_emits_ticks_that_were_due_earlier() -> None:
    assembler = FeatureAssembler(FeatureSpec(motor=True))
    for time in (0, 10 * MS, 20 * MS):
        assert assembler.push_emg(time, CHANNEL_OFFSET) == []
    assembler.push_motor(5 * MS, 3.0)  # would allow a tick at 10 ms, but that was due at 10 ms
    ticks = assembler.push_emg(30 * MS, CHANNEL_OFFSET)
    assert [tick.tick_index for tick in ticks] == [3]


# --- streaming = batch ---------------------------------------------------------------------

gap_ns = st.one_of(st.sampled_from([MS, 2 * MS, 5 * MS, 10 * MS, 20 * MS, 25 * MS]),
                   st.integers(1, 30 * MS))  # fmt: skip


@st.composite
def multi_rate_streams(draw: st.DrawFn) -> tuple[FeatureSpec, Streams]:
    spec = FeatureSpec(
        emg_kind=draw(st.sampled_from(["raw", "envelope"])),
        envelope_window_samples=draw(st.integers(1, 6)),
        motor=draw(st.booleans()),
        joint_angle=draw(st.booleans()),
        pressure=draw(st.booleans()),
    )
    value = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)

    def times(min_gap: int, max_size: int) -> list[int]:
        start = draw(st.one_of(st.sampled_from([0, 10 * MS]), st.integers(0, 40 * MS)))
        gaps = draw(st.lists(st.one_of(st.just(min_gap), gap_ns), max_size=max_size))
        return list(np.cumsum([start, *gaps]).tolist())

    emg_times = times(1, 40)
    streams: Streams = {
        "emg": (emg_times, [draw(st.lists(value, min_size=8, max_size=8)) for _ in emg_times])
    }
    for modality in spec.held_modalities:
        held_times = times(0, 20)  # repeated times are allowed for these
        streams[modality] = (held_times, [draw(value) for _ in held_times])
    return spec, streams


@settings(max_examples=300, deadline=None)
@given(case=multi_rate_streams(), restart_fraction=st.floats(0.0, 1.0))
def test_streaming_equals_batch_exactly(
    case: tuple[FeatureSpec, Streams], restart_fraction: float
) -> None:
    spec, streams = case
    n_events = sum(len(times) for times, _ in streams.values())
    restart_after = round(restart_fraction * n_events)
    batch_features, batch_times = run_batch(spec, streams)
    stream_features, stream_times = run_streaming(spec, streams, restart_after=restart_after)
    np.testing.assert_array_equal(stream_times, batch_times)
    assert np.array_equal(stream_features, batch_features)
    assert batch_features.shape == (batch_times.shape[0], len(spec.feature_names))
    if batch_times.size:
        np.testing.assert_array_equal(np.diff(batch_times), 10 * MS)


# --- bad input -----------------------------------------------------------------------------


def started_assembler() -> FeatureAssembler:
    assembler = FeatureAssembler(FeatureSpec(emg_kind="raw", motor=True, joint_angle=True))
    assembler.push_motor(10 * MS, 1.0)
    assembler.push_joint_angle(10 * MS, 0.5)
    assembler.push_emg(10 * MS, CHANNEL_OFFSET)
    return assembler


@pytest.mark.parametrize(
    ("push", "expected"),
    [
        (lambda a: a.push_emg(20 * MS, [1.0] * 7), r"emg: expected 8 values, got shape \(7,\)"),
        (lambda a: a.push_emg(20 * MS, [1.0, 2.0, np.nan, 4, 5, 6, 7, 8]),
         "emg: channel 2 value nan is not finite"),
        (lambda a: a.push_emg(20 * MS, ["abc"] * 8), "emg: .*'abc'.* is not a vector of numbers"),
        (lambda a: a.push_emg(10 * MS, CHANNEL_OFFSET),
         "emg: sensor time 10000000 ns does not advance past the previous 10000000 ns"),
        (lambda a: a.push_emg(20.5, CHANNEL_OFFSET),
         "emg: sensor time 20.5 is not an integer number of nanoseconds"),
        (lambda a: a.push_motor(20 * MS, np.inf), "motor: value inf is not finite"),
        (lambda a: a.push_motor(20 * MS, "3"), "motor: value '3' is not a number"),
        (lambda a: a.push_joint_angle(5 * MS, 0.0),
         "joint_angle: sensor time 5000000 ns goes back before 10000000 ns"),
        (lambda a: a.push_pressure(20 * MS, 1.0),
         "pressure: not a modality of this feature assembler"),
    ],
)  # fmt: skip
def test_rejected_input_names_modality_and_value_and_changes_nothing(
    push: Any, expected: str
) -> None:
    assembler = started_assembler()
    before = assembler.to_dict()
    with pytest.raises(InvalidInputError, match=expected):
        push(assembler)
    assert assembler.to_dict() == before
    # And it carries on exactly like an assembler that never saw the bad input.
    reference = started_assembler()
    for candidate in (assembler, reference):
        candidate.push_motor(15 * MS, 2.0)
    (tick,) = assembler.push_emg(20 * MS, CHANNEL_OFFSET + 1)
    (expected_tick,) = reference.push_emg(20 * MS, CHANNEL_OFFSET + 1)
    assert tick.tick_index == expected_tick.tick_index
    assert np.array_equal(tick.features, expected_tick.features)


@pytest.mark.parametrize(
    ("streams", "expected"),
    [
        ({"emg": ([0, 0], [CHANNEL_OFFSET] * 2)}, "emg: sensor time 0 ns at sample 1"),
        ({"emg": ([0], [CHANNEL_OFFSET[:7]])}, r"emg: values shape \(1, 7\)"),
        ({"emg": ([0, MS], [CHANNEL_OFFSET, CHANNEL_OFFSET * np.nan])},
         "emg: sample 1 holds a non-finite value"),
        ({"emg": ([0], [CHANNEL_OFFSET]), "motor": ([5, 4], [0.0, 1.0])},
         "motor: sensor time 4 ns at sample 1 does not advance"),
        ({"emg": ([0], [CHANNEL_OFFSET]), "pressure": ([0], [0.0])},
         "pressure: stream is present, but the feature spec disagrees"),
    ],
)  # fmt: skip
def test_batch_rejects_bad_streams(streams: Streams, expected: str) -> None:
    spec = FeatureSpec(motor="motor" in streams)
    with pytest.raises(InvalidInputError, match=expected):
        run_batch(spec, streams)


def test_batch_rejects_missing_stream_of_a_present_modality() -> None:
    with pytest.raises(InvalidInputError, match="joint_angle: stream is absent"):
        run_batch(FeatureSpec(joint_angle=True), {"emg": ([0], [CHANNEL_OFFSET])})


def corrupt(document: dict[str, Any], path: tuple[str, ...], value: Any) -> dict[str, Any]:
    document = json.loads(json.dumps(document))
    target = document
    for key in path[:-1]:
        target = target[key]
    if value is KeyError:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return document


@pytest.mark.parametrize(
    ("path", "value", "expected"),
    [
        (("version",), 2, "'version'"),
        (("next_tick_index",), KeyError, "'next_tick_index'"),
        (("next_tick_index",), "3", "'next_tick_index'"),
        (("spec", "emg_kind"), "rms", "'spec.emg_kind'"),
        (("surprise",), 1, "'surprise'"),
        (("emg_rows",), [[1.0] * 8] * 41, "'emg_rows'"),
        (("emg_rows",), [], "'emg_rows'"),
        (("held", "motor", "sample_values"), [], "'held.motor.sample_values'"),
        (("held", "motor", "sample_times_ns"), [3, 2], "'held.motor.sample_times_ns'"),
        (("held", "motor"), KeyError, "'held'"),
    ],
)
def test_malformed_state_is_rejected_naming_the_field(
    path: tuple[str, ...], value: Any, expected: str
) -> None:
    assembler = started_assembler()
    assembler.push_motor(15 * MS, 2.0)
    document = corrupt(assembler.to_dict(), path, value)
    with pytest.raises(InvalidInputError, match=expected):
        FeatureAssembler.from_dict(document)


def test_state_round_trips_through_json() -> None:
    assembler = started_assembler()
    assembler.push_motor(15 * MS, 2.0)
    document = assembler.to_dict()
    restored = FeatureAssembler.from_dict(json.loads(json.dumps(document)))
    assert restored.to_dict() == document
