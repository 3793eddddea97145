"""Model documents: lossless JSON round trip, validation on load, seeded reproducibility."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from orthosis.algorithm.algorithm_config import AlgorithmConfig
from orthosis.algorithm.batch import run_stream
from orthosis.algorithm.methods import METHODS, train
from orthosis.errors import ModelFormatError
from orthosis.model.model_file import load_model, model_from_dict, save_model
from orthosis.recording import ALL_FEATURE_NAMES, Recording

from .stream_fixtures import SyntheticSubject


def synthetic_recording(seed: int, n: int = 800) -> Recording:
    rng = np.random.default_rng(seed)
    features, labels = SyntheticSubject.draw(rng).stream(rng, n)
    return Recording(
        name=f"synthetic-{seed}",
        tick_time_ns=np.arange(n, dtype=np.int64) * 10_000_000,
        features=features,
        feature_names=ALL_FEATURE_NAMES,
        labels=labels.astype(np.int8),
    )


@pytest.mark.parametrize("method", METHODS)
def test_round_trip_is_lossless(method: str, tmp_path: Path) -> None:
    model = train(method, synthetic_recording(1), seed=3)  # type: ignore[arg-type]
    path = tmp_path / "model.json"
    save_model(model, path)
    loaded = load_model(path)
    assert loaded.document == model.document
    for a, b in zip(model.ensemble.learners, loaded.ensemble.learners, strict=True):
        np.testing.assert_array_equal(a.covariance, b.covariance)
        np.testing.assert_array_equal(a.means, b.means)
    np.testing.assert_array_equal(model.standardiser.scale, loaded.standardiser.scale)
    assert not list(tmp_path.glob("*.tmp"))


def test_same_seed_same_ensemble_different_seed_different() -> None:
    recording = synthetic_recording(2)
    first = train("dssm-partial", recording, seed=5)
    again = train("dssm-partial", recording, seed=5)
    other = train("dssm-partial", recording, seed=6)
    assert first.document == again.document
    assert first.ensemble.subsets != other.ensemble.subsets
    test = synthetic_recording(4, n=3000)
    features = first.standardiser.transform(test.features)
    a = run_stream(first.ensemble, first.document.algorithm, features)
    b = run_stream(again.ensemble, again.document.algorithm, features)
    np.testing.assert_array_equal(a.commands, b.commands)


def test_sm_and_dssm_start_from_the_same_ensemble() -> None:
    recording = synthetic_recording(3)
    sm = train("sm-partial", recording, seed=9)
    dssm = train("dssm-partial", recording, seed=9)
    assert sm.document.learners == dssm.document.learners
    assert (sm.document.algorithm.adapt, dssm.document.algorithm.adapt) == (False, True)
    assert 5 <= len(sm.document.learners) <= 10


def test_supervised_emg_methods_use_one_learner_on_the_emg() -> None:
    model = train("se-partial", synthetic_recording(3))
    assert [learner.features for learner in model.document.learners] == [list(range(8))]


def test_training_does_not_mutate_the_recording() -> None:
    recording = synthetic_recording(5)
    before = recording.features.copy()
    train("dssm-partial", recording)
    np.testing.assert_array_equal(recording.features, before)


def valid_document() -> dict[str, object]:
    loaded: dict[str, object] = json.loads(train("sm-partial", synthetic_recording(1)).to_json())
    return loaded


@pytest.mark.parametrize(
    ("mutate", "expected"),
    [
        (lambda d: d.update(format="something-else"), "not an orthosis model"),
        (lambda d: d.update(format_version=99), "format version 99 is not supported"),
        (lambda d: d["learners"][0]["features"].__setitem__(-1, 99), "outside"),
        (lambda d: d["learners"][0]["covariance"].pop(), "covariance"),
        (lambda d: d["learners"][0].update(class_counts=[0, 0, 0]), "never trained"),
        (lambda d: d["standardiser"].update(scale=[1.0]), "standardiser"),
        (lambda d: d.update(feature_names=["e1", "nose", *d["feature_names"][2:]]), "unknown"),
        (lambda d: d.update(method="magic"), "method"),
    ],
)
def test_invalid_documents_are_refused_with_a_reason(mutate, expected: str) -> None:  # type: ignore[no-untyped-def]
    document = valid_document()
    mutate(document)
    with pytest.raises(ModelFormatError, match=expected):
        model_from_dict(document)


def test_truncated_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "model.json"
    path.write_text(train("sm-partial", synthetic_recording(1)).to_json()[:200])
    with pytest.raises(ModelFormatError, match="cannot read a JSON model"):
        load_model(path)


def test_algorithm_defaults_are_the_papers() -> None:
    config = AlgorithmConfig()
    assert config.median_window_samples == 26
    assert (config.oracle.confident_entropy, config.oracle.unconfident_entropy) == (0.2, 0.8)
    assert (config.oracle.correction_entropy, config.oracle.pool_size) == (0.6, 200)


def test_aligned_model_is_format_2_and_paper_models_stay_format_1(tmp_path: Path) -> None:
    """Version 2 only adds the alignment block: the paper's models are written as before and
    a version-1 file is still read; the shift in force survives a save and load."""
    recording = synthetic_recording(2)
    paper = train("dssm-partial", recording, seed=3)
    ours = train("aligned-dssm", recording, seed=3)
    assert paper.document.format_version == 1
    assert paper.document.alignment is None
    assert ours.document.format_version == 2
    assert ours.ensemble.subsets == paper.ensemble.subsets  # same seed, same ensemble
    turned = ours.with_update(ours.ensemble, oracle_updates=0, shift=5, realignments=1)
    path = tmp_path / "turned.json"
    save_model(turned, path)
    loaded = load_model(path)
    assert loaded.alignment_shift == 5
    assert loaded.version == 1
    aligner = loaded.new_aligner()
    assert aligner is not None
    assert aligner.shift == 5
    old = json.loads(paper.to_json())
    assert model_from_dict(old).document == paper.document


@pytest.mark.parametrize(
    ("mutate", "expected"),
    [
        (lambda d: d.update(format_version=1), "format_version 2"),
        (
            lambda d: d.update(method="dssm-partial"),
            "goes with methods aligned-dssm and tracking-dssm",
        ),
        (lambda d: d["alignment"].update(shift=8), "alignment.shift"),
        (lambda d: d["alignment"].update(means=[[0.0] * 8] * 2), "alignment means"),
    ],
)
def test_invalid_alignment_blocks_are_refused(mutate, expected: str) -> None:  # type: ignore[no-untyped-def]
    document = json.loads(train("aligned-dssm", synthetic_recording(2), seed=3).to_json())
    mutate(document)
    with pytest.raises(ModelFormatError, match=expected):
        model_from_dict(document)
