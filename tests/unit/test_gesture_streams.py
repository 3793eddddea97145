"""Stream construction from holds, on hand-made signals: protocol order, the equal-power
cross-fade, envelopes and labels on the tick grid, and the active-span rule."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from orthosis.datasets.gesture_streams import (
    CROSSFADE_SAMPLES,
    Hold,
    Repetition,
    active_span,
    crossfade,
    protocol_holds,
    stream_recording,
)
from orthosis.errors import InvalidInputError
from orthosis.features.feature_stage import emg_envelope
from orthosis.intents import Intent
from orthosis.recording import EMG_FEATURE_NAMES

MS = 1_000_000


def constant(source: str, n: int, value: float, intent: Intent) -> Hold:
    return Hold.whole(source, np.full((n, 8), value), intent)


def noise(source: str, n: int, scale: float, intent: Intent, seed: int) -> Hold:
    return Hold.whole(source, np.random.default_rng(seed).normal(0.0, scale, (n, 8)), intent)


def run_lengths(labels: NDArray[np.int8]) -> list[int]:
    """The label sequence with repeats collapsed: [0, 0, 1, 1, 0] → [0, 1, 0]."""
    changes = np.flatnonzero(np.diff(labels)) + 1
    return [int(v) for v in labels[np.concatenate([[0], changes])]]


def test_protocol_order_splits_the_rest_recording_in_halves() -> None:
    repetitions = [
        Repetition(
            rest=constant(f"rest{r}", 101, 1.0, Intent.RELAX),
            open=constant(f"open{r}", 60, 2.0, Intent.OPEN),
            close=constant(f"close{r}", 70, 3.0, Intent.CLOSE),
        )
        for r in range(2)
    ]
    holds = protocol_holds(repetitions)
    assert [h.source for h in holds] == [
        "rest0[:50]",
        "open0",
        "rest0[50:]",
        "close0",
        "rest1[:50]",
        "open1",
        "rest1[50:]",
        "close1",
    ]
    assert [h.raw.shape[0] for h in holds] == [50, 60, 51, 70] * 2


def test_crossfade_is_equal_power_and_switches_labels_at_its_middle() -> None:
    ones = constant("ones", 100, 1.0, Intent.RELAX)
    zeros = constant("zeros", 100, 0.0, Intent.OPEN)
    overlap = slice(100 - CROSSFADE_SAMPLES, 100)
    fade_out = crossfade([ones, zeros]).raw[overlap, 0]
    fade_in = crossfade([zeros, ones]).raw[overlap, 0]
    np.testing.assert_allclose(fade_out**2 + fade_in**2, 1.0)
    assert np.all(np.diff(fade_out) < 0)  # a ramp, not a cut
    assert 0.0 < fade_out[-1] < 0.1
    assert 0.9 < fade_out[0] < 1.0
    joined = crossfade([ones, zeros])
    assert joined.raw.shape == (200 - CROSSFADE_SAMPLES, 8)
    half = CROSSFADE_SAMPLES // 2
    np.testing.assert_array_equal(joined.labels[: 100 - half], Intent.RELAX)
    np.testing.assert_array_equal(joined.labels[100 - half :], Intent.OPEN)


def test_crossfade_keeps_the_envelope_level_of_equal_noise() -> None:
    # Two independent noise holds of the same scale: the seam must not dip (a linear fade
    # would lose about 30 % of the amplitude at its middle).
    holds = [noise(f"n{i}", 4000, 10.0, Intent.RELAX, seed=i) for i in range(30)]
    joined = crossfade(holds)
    seam = np.concatenate([joined.raw[k * 3960 : k * 3960 + 40] for k in range(1, 30)])
    elsewhere = joined.raw[100:3800]
    assert np.std(seam) == pytest.approx(np.std(elsewhere), rel=0.05)


def test_short_holds_shorten_the_overlap() -> None:
    holds = [constant("a", 10, 1.0, Intent.RELAX), constant("b", 300, 2.0, Intent.OPEN)]
    assert crossfade(holds).raw.shape[0] == 300  # overlap 10, not 40


def test_stream_features_are_the_envelope_of_the_joined_signal_at_even_samples() -> None:
    holds = [
        noise("r", 400, 2.0, Intent.RELAX, 1),
        noise("o", 400, 30.0, Intent.OPEN, 2),
        noise("c", 401, 20.0, Intent.CLOSE, 3),
    ]
    recording = stream_recording("synthetic", holds)
    joined = crossfade(holds)
    n_samples = 1201 - 2 * CROSSFADE_SAMPLES
    assert recording.name == "synthetic"
    assert recording.feature_names == EMG_FEATURE_NAMES
    assert recording.n_ticks == (n_samples - 1) // 2 + 1
    np.testing.assert_array_equal(recording.tick_time_ns, np.arange(recording.n_ticks) * 10 * MS)
    np.testing.assert_array_equal(recording.features, emg_envelope(joined.raw)[::2])
    assert recording.labels is not None
    np.testing.assert_array_equal(recording.labels, joined.labels[::2])
    assert run_lengths(recording.labels) == [0, 1, 2]
    # Deep inside the open hold the envelope is the hold's own mean |x| over 40 samples.
    open_raw = holds[1].raw
    tick = 300  # stream sample 600 = open hold sample 600 - (400 - 40) = 240
    np.testing.assert_allclose(
        recording.features[tick], np.abs(open_raw[201:241]).mean(axis=0), rtol=1e-12
    )


def test_bad_holds_are_refused() -> None:
    with pytest.raises(InvalidInputError, match=r"f.dat: raw EMG shape \(3, 7\)"):
        Hold.whole("f.dat", np.zeros((3, 7)), Intent.RELAX)
    with pytest.raises(InvalidInputError, match=r"g: labels shape \(2,\) != \(3,\)"):
        Hold("g", np.zeros((3, 8)), np.zeros(2, dtype=np.int8))
    with pytest.raises(InvalidInputError, match="cannot be split"):
        constant("one", 1, 0.0, Intent.RELAX).halves()
    with pytest.raises(InvalidInputError, match="at least one hold"):
        crossfade([])


def test_active_span_closes_short_gaps_and_takes_the_longest_run() -> None:
    level = np.array([0, 5, 5, 0, 5, 0, 0, 0, 5, 5, 5, 5, 5, 0, 0, 0, 5], dtype=np.float64)
    assert active_span(level, 1.0, max_gap=1) == (8, 13)  # 5 ticks beat 1..4 (4 ticks)
    assert active_span(level, 1.0, max_gap=3) == (1, 17)
    assert active_span(level, 1.0, max_gap=0) == (8, 13)
    assert active_span(level, 9.0, max_gap=3) is None


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.booleans(), min_size=1, max_size=60),
    st.integers(min_value=0, max_value=5),
)
def test_active_span_matches_a_brute_force_search(above: list[bool], max_gap: int) -> None:
    level = np.array(above, dtype=np.float64)
    span = active_span(level, 0.5, max_gap=max_gap)
    # Reference: all maximal runs that start and end above and contain no gap > max_gap.
    runs: list[tuple[int, int]] = []
    i = 0
    while i < len(above):
        if not above[i]:
            i += 1
            continue
        end = i
        j = i
        while j < len(above):
            if above[j]:
                end = j
                j += 1
            elif j - end > max_gap:
                break
            else:
                j += 1
        runs.append((i, end + 1))
        i = end + 1
    if not runs:
        assert span is None
        return
    longest = max(b - a for a, b in runs)
    assert span == next(run for run in runs if run[1] - run[0] == longest)
