"""Training of the paper's four methods (Sec. VI-B) from a labelled recording."""

from __future__ import annotations

from collections.abc import Sequence
from typing import get_args

import numpy as np

from orthosis.algorithm_config import AlgorithmConfig
from orthosis.ensemble import fit_ensemble, random_subsets
from orthosis.errors import InvalidInputError
from orthosis.model_file import Method, Model, build_model
from orthosis.recording import Recording
from orthosis.standardisation import Standardiser

METHODS: tuple[Method, ...] = get_args(Method)
SUPERVISED_EMG: tuple[Method, ...] = ("se-full", "se-partial")


def parse_method(name: str) -> Method:
    for method in METHODS:
        if method == name:
            return method
    raise InvalidInputError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")


def train(
    method: Method,
    recording: Recording,
    *,
    seed: int = 0,
    subsets: Sequence[Sequence[int]] | None = None,
    algorithm: AlgorithmConfig | None = None,
) -> Model:
    """Fit standardisation and the method's ensemble on a labelled ``recording``.

    se-*: one learner on the EMG features. sm-/dssm-partial: η and subsets drawn from
    ``seed`` (so both get the same initial ensemble for the same seed), or ``subsets`` as
    given; dssm-partial adapts, the others stay static.
    """
    if recording.labels is None:
        raise InvalidInputError(f"recording {recording.name!r} has no labels to train on")
    standardiser = Standardiser.fit(recording.features)
    features = standardiser.transform(recording.features)
    if method in SUPERVISED_EMG:
        emg = recording.emg_columns()
        if not emg:
            raise InvalidInputError(f"recording {recording.name!r} has no EMG features")
        chosen: tuple[tuple[int, ...], ...] = (tuple(emg),)
    elif subsets is not None:
        chosen = tuple(tuple(int(i) for i in subset) for subset in subsets)
    else:
        chosen = random_subsets(len(recording.feature_names), np.random.default_rng(seed))
    ensemble = fit_ensemble(features, recording.labels, chosen)
    base = algorithm if algorithm is not None else AlgorithmConfig()
    return build_model(
        method=method,
        feature_names=recording.feature_names,
        standardiser=standardiser,
        ensemble=ensemble,
        algorithm=base.model_copy(update={"adapt": method == "dssm-partial"}),
        training={"recording": recording.name, "ticks": recording.n_ticks, "seed": seed},
    )
