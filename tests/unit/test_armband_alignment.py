"""The armband re-alignment detector on its own: what it can and cannot identify."""

from __future__ import annotations

import numpy as np

from orthosis.algorithm.armband_alignment import (
    AlignmentSettings,
    align_stream,
    fit_alignment_model,
    shift_emg,
)
from orthosis.algorithm.standardisation import Standardiser
from orthosis.model.model_file import AlignmentDocument, alignment_document


def symmetric_session(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Envelopes whose "open" pattern (electrodes 1-4) turned by 4 is the "close" pattern."""
    labels = np.repeat(rng.integers(0, 3, n // 100 + 1), 100)[:n]
    features = rng.gamma(4.0, 2.0, (n, 8))
    features[labels == 1, :4] += 40.0
    features[labels == 2, 4:] += 40.0
    return features, labels


def test_a_shift_the_calibration_cannot_tell_apart_is_never_chosen() -> None:
    rng = np.random.default_rng(4)
    settings = AlignmentSettings()
    calibration, labels = symmetric_session(rng, 1500)
    standardiser = Standardiser.fit(calibration)
    model = fit_alignment_model(
        standardiser.transform(calibration),
        labels,
        tuple(range(8)),
        standardiser.mean,
        standardiser.scale,
        settings,
    )
    assert model.separation[0] == 0.0
    assert model.separation[4] < settings.min_separation_nats  # open <-> close
    assert min(model.separation[[1, 2, 3, 5, 6, 7]]) > settings.min_separation_nats
    test, _ = symmetric_session(rng, 20_000)
    assert align_stream(model, settings, standardiser.transform(test)).realignments == ()
    # Turned by two electrodes it is identifiable again, and found.
    turned = standardiser.transform(np.roll(test, 2, axis=1))
    found = align_stream(model, settings, turned).realignments
    assert found
    assert found[-1].shift == 6


def test_shift_zero_is_the_identity_and_shifts_permute_the_emg_only() -> None:
    rng = np.random.default_rng(1)
    raw = rng.normal(50.0, 10.0, (30, 11))
    standardiser = Standardiser.fit(raw)
    features = standardiser.transform(raw)
    labels = np.arange(30) % 3
    model = fit_alignment_model(
        features, labels, tuple(range(8)), standardiser.mean, standardiser.scale,
        AlignmentSettings(),
    )  # fmt: skip
    assert shift_emg(model, features, 0) is features
    assert shift_emg(model, features, 8) is features
    moved = shift_emg(model, features, 3)
    np.testing.assert_array_equal(moved[:, 8:], features[:, 8:])
    turned = raw.copy()
    turned[:, :8] = np.roll(raw[:, :8], 3, axis=1)
    np.testing.assert_allclose(moved, standardiser.transform(turned), rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(features, standardiser.transform(raw))  # input untouched


def separate_session(
    rng: np.random.Generator, n: int, open_electrodes: list[int]
) -> tuple[np.ndarray, np.ndarray]:
    """The "open" pattern on ``open_electrodes``, "close" always on electrodes 5-6; every
    class lasts 20 ticks at a time, so a detector block sees more than one."""
    labels = np.repeat(rng.integers(0, 3, n // 20 + 1), 20)[:n]
    features = rng.gamma(4.0, 2.0, (n, 8))
    features[np.ix_(labels == 1, open_electrodes)] += 40.0
    features[np.ix_(labels == 2, [5, 6])] += 40.0
    return features, labels


def test_the_fit_gate_keeps_a_pattern_change_from_being_taken_for_a_turn() -> None:
    """Only "open" moves by one electrode, "close" stays: turning back by one fits the open
    blocks and ruins the close ones. Without the gate the open blocks alone win the CUSUM;
    with it no shift fits like calibration, so none is taken. A real turn still is."""
    rng = np.random.default_rng(7)
    calibration, labels = separate_session(rng, 3000, [0, 1])
    standardiser = Standardiser.fit(calibration)
    gated = AlignmentSettings()
    ungated = AlignmentSettings(fit_margin=None)
    models = {
        settings.fit_margin: fit_alignment_model(
            standardiser.transform(calibration),
            labels,
            tuple(range(8)),
            standardiser.mean,
            standardiser.scale,
            settings,
        )
        for settings in (gated, ungated)
    }
    assert np.isfinite(models[gated.fit_margin].fit_level)
    assert models[None].fit_level == -np.inf
    changed, _ = separate_session(rng, 20_000, [1, 2])
    stream = standardiser.transform(changed)
    assert align_stream(models[None], ungated, stream).realignments  # the failure without it
    assert align_stream(models[gated.fit_margin], gated, stream).realignments == ()
    same, _ = separate_session(rng, 20_000, [0, 1])
    turned = standardiser.transform(np.roll(same, 3, axis=1))
    found = align_stream(models[gated.fit_margin], gated, turned).realignments
    assert [event.shift for event in found] == [5]


def test_a_document_without_a_fit_level_runs_ungated() -> None:
    rng = np.random.default_rng(2)
    calibration, labels = separate_session(rng, 1500, [0, 1])
    standardiser = Standardiser.fit(calibration)
    settings = AlignmentSettings()
    model = fit_alignment_model(
        standardiser.transform(calibration), labels, tuple(range(8)), standardiser.mean,
        standardiser.scale, settings,
    )  # fmt: skip
    document = alignment_document(model, [500, 500, 500], settings)
    assert document.fit_level_nats == model.fit_level
    assert document.to_model(standardiser).fit_level == model.fit_level
    old = AlignmentDocument.model_validate(document.model_dump(exclude={"fit_level_nats"}))
    assert old.to_model(standardiser).fit_level == -np.inf
