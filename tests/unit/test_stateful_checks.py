"""One generic check suite for every stateful piece (as river does for its estimators):
JSON state round trip, purity of inputs, determinism."""

from __future__ import annotations

import json
from collections.abc import Callable

import numpy as np
import pytest

from orthosis.algorithm.algorithm_config import AlgorithmConfig, OracleSettings
from orthosis.algorithm.armband_alignment import (
    AlignmentModel,
    AlignmentSettings,
    ArmbandAligner,
    fit_alignment_model,
)
from orthosis.algorithm.streaming import DeviceStream, InferenceState, OracleState

from .stream_fixtures import subject_and_ensemble

Runner = Callable[[np.ndarray], list[object]]
# A short block and a low threshold, so the aligner re-aligns within the short test streams;
# a wide fit gate (still on, so its smoothed fits are part of the round trip), because the
# simulated drift leaves even the right shift at the edge of the default gate.
ALIGNMENT = AlignmentSettings(block_ticks=7, threshold_nats=5.0, allowance_nats=0.0, fit_margin=2.0)


def alignment_model() -> AlignmentModel:
    rng = np.random.default_rng(9)
    subject, _ = subject_and_ensemble(rng)
    features, labels = subject.stream(np.random.default_rng(1), 600, drift_scale=0.0)
    return fit_alignment_model(
        features, labels, tuple(range(8)), np.zeros(11), np.ones(11), ALIGNMENT
    )


def make_runners() -> dict[
    str, tuple[Callable[[], object], Callable[[object, np.ndarray], object]]
]:
    rng = np.random.default_rng(9)
    _, ensemble = subject_and_ensemble(rng)
    config = AlgorithmConfig(oracle=OracleSettings(pool_size=20, unconfident_entropy=0.3))

    def inference_step(state: object, row: np.ndarray) -> object:
        assert isinstance(state, InferenceState)
        out = state.step(row, config)
        return (out.intent, out.command, out.ensemble.tolist())

    def oracle_step(state: object, row: np.ndarray) -> object:
        assert isinstance(state, OracleState)
        probe = InferenceState(ensemble, config)
        out = probe.step(row, config)
        updated = state.observe(ensemble, row, out.filtered, out.entropies, config.oracle)
        return (state.pooled, None if updated is None else updated.learners[0].n_samples)

    def stream_step(state: object, row: np.ndarray) -> object:
        assert isinstance(state, DeviceStream)
        out = state.step(row)
        return (out.intent, out.command, state.oracle.oracle_updates)

    def aligner_step(state: object, row: np.ndarray) -> object:
        assert isinstance(state, ArmbandAligner)
        turned = np.roll(row[:8], 3)  # an armband turned by three electrodes
        aligned = state.align(np.concatenate([turned, row[8:]]))
        realignment = state.observe(aligned)
        return (state.shift, aligned.tolist(), realignment)

    model = alignment_model()
    return {
        "inference": (lambda: InferenceState(ensemble, config), inference_step),
        "oracle": (lambda: OracleState(ensemble.size), oracle_step),
        "device-stream": (lambda: DeviceStream(ensemble, config), stream_step),
        "armband-aligner": (lambda: ArmbandAligner(model, ALIGNMENT), aligner_step),
        "aligned-device-stream": (
            lambda: DeviceStream(ensemble, config, ArmbandAligner(model, ALIGNMENT)),
            stream_step,
        ),
    }


RUNNERS = make_runners()
ALIGNMENT_MODEL = alignment_model()


def restore(kind: str, state: object) -> object:
    config = AlgorithmConfig(oracle=OracleSettings(pool_size=20, unconfident_entropy=0.3))
    document = json.loads(json.dumps(state.to_dict()))  # type: ignore[attr-defined]
    if kind == "inference":
        return InferenceState.from_dict(document, config)
    if kind == "oracle":
        return OracleState.from_dict(document)
    if kind == "armband-aligner":
        aligner = ArmbandAligner(ALIGNMENT_MODEL, ALIGNMENT)
        aligner.restore(document)
        return aligner
    if kind == "aligned-device-stream":
        return DeviceStream.from_dict(document, config, ArmbandAligner(ALIGNMENT_MODEL, ALIGNMENT))
    return DeviceStream.from_dict(document, config)


def stream(seed: int = 3, n: int = 400) -> np.ndarray:
    rng = np.random.default_rng(9)
    subject, _ = subject_and_ensemble(rng)
    features, _ = subject.stream(np.random.default_rng(seed), n)
    return features


@pytest.mark.parametrize("kind", sorted(RUNNERS))
def test_json_round_trip_mid_stream_continues_identically(kind: str) -> None:
    make, step = RUNNERS[kind]
    rows = stream()
    reference = make()
    expected = [step(reference, row) for row in rows]
    first = make()
    head = [step(first, row) for row in rows[:150]]
    resumed = restore(kind, first)
    tail = [step(resumed, row) for row in rows[150:]]
    assert head + tail == expected


@pytest.mark.parametrize("kind", sorted(RUNNERS))
def test_inputs_are_not_mutated(kind: str) -> None:
    make, step = RUNNERS[kind]
    rows = stream()
    copy = rows.copy()
    state = make()
    for row in rows:
        step(state, row)
    np.testing.assert_array_equal(rows, copy)


@pytest.mark.parametrize("kind", sorted(RUNNERS))
def test_two_fresh_states_agree(kind: str) -> None:
    make, step = RUNNERS[kind]
    rows = stream(seed=5)
    a, b = make(), make()
    assert [step(a, row) for row in rows] == [step(b, row) for row in rows]


def test_the_aligner_check_is_not_vacuous() -> None:
    make, step = RUNNERS["armband-aligner"]
    state = make()
    outputs = [step(state, row) for row in stream()]
    assert any(out[2] is not None for out in outputs)  # type: ignore[index]
