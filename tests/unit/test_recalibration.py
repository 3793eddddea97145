"""Which announced models a service may switch to: the same lineage (an oracle update), or a
recalibration — the same method and features trained afresh — but nothing else."""

from __future__ import annotations

import numpy as np

from orthosis.algorithm.methods import train
from orthosis.intents import Intent
from orthosis.model.model_file import Model
from orthosis.model.model_lineage import incompatibility, is_recalibration
from orthosis.recording import Recording


def recording(seed: int, name: str, columns: int = 11) -> Recording:
    rng = np.random.default_rng(seed)
    labels = np.repeat(np.array([int(i) for i in Intent], dtype=np.int8), 100)
    features = rng.normal(size=(labels.shape[0], columns)) + labels[:, None]
    names = ("e1", "e2", "e3", "e4", "e5", "e6", "e7", "e8", "motor", "d_joint", "d_pressure")
    return Recording(
        name=name,
        tick_time_ns=np.arange(labels.shape[0], dtype=np.int64) * 10_000_000,
        features=features,
        feature_names=names[:columns],
        labels=labels,
    )


def model(seed: int, name: str, columns: int = 11) -> Model:
    return train("dssm-partial", recording(seed, name, columns), seed=0)


def test_an_oracle_update_is_the_same_lineage_not_a_recalibration() -> None:
    running = model(1, "first")
    updated = running.with_update(running.ensemble, oracle_updates=1, shift=0, realignments=0)
    assert incompatibility(running, updated) is None
    assert not is_recalibration(running, updated)


def test_a_model_trained_afresh_is_a_recalibration() -> None:
    running, calibrated = model(1, "first"), model(2, "calibration")
    assert incompatibility(running, calibrated) is not None  # new standardisation
    assert is_recalibration(running, calibrated)


def test_other_features_or_method_are_never_a_recalibration() -> None:
    running = model(1, "first")
    assert not is_recalibration(running, model(2, "emg only", columns=8))
    other_method = train("sm-partial", recording(2, "calibration"), seed=0)
    assert not is_recalibration(running, other_method)
