"""Training of the paper's four methods (Sec. VI-B) and of ours, from a labelled recording:
aligned-dssm (DSSM-partial behind an unsupervised armband re-alignment) and tracking-dssm
(aligned-dssm whose class means also follow the session, unsupervised: ``class_tracking``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, get_args

import numpy as np
from numpy.typing import NDArray

from orthosis.algorithm.algorithm_config import AlgorithmConfig
from orthosis.algorithm.armband_alignment import AlignmentSettings, fit_alignment_model
from orthosis.algorithm.class_tracking import TrackingSettings
from orthosis.algorithm.ensemble import fit_ensemble, random_subsets
from orthosis.algorithm.standardisation import Standardiser
from orthosis.errors import InvalidInputError
from orthosis.intents import N_CLASSES
from orthosis.model.model_file import (
    ALIGNED_METHODS,
    AlignmentDocument,
    Method,
    Model,
    TrackingDocument,
    alignment_document,
    build_model,
)
from orthosis.recording import EMG_FEATURE_NAMES, Recording

METHODS: tuple[Method, ...] = get_args(Method)
SUPERVISED_EMG: tuple[Method, ...] = ("se-full", "se-partial")
ADAPTIVE: tuple[Method, ...] = ("dssm-partial", "aligned-dssm", "tracking-dssm")
PAPER_METHODS: tuple[Method, ...] = METHODS[:4]
OUR_METHODS: tuple[Method, ...] = ("aligned-dssm", "tracking-dssm")
# The method this project puts forward as its own (``orthosis evaluate`` names it).
OUR_METHOD: Method = "tracking-dssm"


def method_origin(method: str) -> Literal["ours", "paper"]:
    """Whether a result's method is this project's own or one of the paper's."""
    return "ours" if method in OUR_METHODS else "paper"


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
    alignment: AlignmentSettings | None = None,
    tracking: TrackingSettings | None = None,
) -> Model:
    """Fit standardisation and the method's ensemble on a labelled ``recording``.

    se-*: one learner on the EMG features. sm-/dssm-partial and aligned-dssm: η and subsets
    drawn from ``seed`` (so all three get the same initial ensemble for the same seed), or
    ``subsets`` as given; dssm-partial and aligned-dssm adapt, the others stay static.
    aligned-dssm and tracking-dssm also fit the armband re-alignment (``alignment``
    settings, or defaults); tracking-dssm also carries the class-mean tracker's settings
    (``tracking``, or defaults), which starts from the same activation model.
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
        algorithm=base.model_copy(update={"adapt": method in ADAPTIVE}),
        training={"recording": recording.name, "ticks": recording.n_ticks, "seed": seed},
        alignment=None
        if method not in ALIGNED_METHODS
        else fit_alignment(recording, standardiser, features, alignment or AlignmentSettings()),
        tracking=None
        if method != "tracking-dssm"
        else TrackingDocument(settings=tracking or TrackingSettings()),
    )


def fit_alignment(
    recording: Recording,
    standardiser: Standardiser,
    standardised: NDArray[np.float64],
    settings: AlignmentSettings,
) -> AlignmentDocument:
    """The calibration's activation model on its eight EMG channels, in electrode order."""
    missing = [name for name in EMG_FEATURE_NAMES if name not in recording.feature_names]
    if missing:
        raise InvalidInputError(
            f"{', '.join(ALIGNED_METHODS)} need all eight EMG channels; recording "
            f"{recording.name!r} lacks {missing}"
        )
    assert recording.labels is not None  # checked by train
    columns = tuple(recording.feature_names.index(name) for name in EMG_FEATURE_NAMES)
    model = fit_alignment_model(
        standardised, recording.labels, columns, standardiser.mean, standardiser.scale, settings
    )
    counts = [int(np.count_nonzero(recording.labels == c)) for c in range(N_CLASSES)]
    return alignment_document(model, counts, settings)
