"""The model document: a versioned JSON format holding everything a service needs to run a
trained method (standardisation, subsets, every learner's means, covariance and counts,
method and settings). Validated on load; no pickles."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from orthosis.algorithm.algorithm_config import AlgorithmConfig
from orthosis.algorithm.armband_alignment import (
    EMG_CHANNELS,
    AlignmentModel,
    AlignmentSettings,
    ArmbandAligner,
)
from orthosis.algorithm.class_tracking import ClassTracker, TrackingSettings
from orthosis.algorithm.ensemble import Ensemble
from orthosis.algorithm.learner_document import (
    LearnerDocument,
    check_class_statistics,
    ensemble_from_documents,
    ensemble_to_documents,
)
from orthosis.algorithm.standardisation import Standardiser
from orthosis.errors import ModelFormatError
from orthosis.recording import ALL_FEATURE_NAMES

MODEL_FORMAT: Literal["orthosis-model"] = "orthosis-model"
# Version 2 adds the optional ``alignment`` block (method aligned-dssm); every version-1
# document is still read, and a model without alignment is still written as version 1.
MODEL_FORMAT_VERSION: Literal[1] = 1
ALIGNED_FORMAT_VERSION: Literal[2] = 2
# Version 3 adds the ``tracking`` block (method tracking-dssm).
TRACKING_FORMAT_VERSION: Literal[3] = 3
READABLE_FORMAT_VERSIONS = (MODEL_FORMAT_VERSION, ALIGNED_FORMAT_VERSION, TRACKING_FORMAT_VERSION)

Method = Literal[
    "se-full", "se-partial", "sm-partial", "dssm-partial", "aligned-dssm", "tracking-dssm"
]
ALIGNED_METHODS: tuple[Method, ...] = ("aligned-dssm", "tracking-dssm")


class StandardiserDocument(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    mean: list[float]
    scale: list[float]


class AlignmentDocument(BaseModel):
    """The armband re-alignment of aligned-dssm: the calibration's activation model on the
    standardised EMG channels, the detector settings, and the shift in force (its live state:
    a snapshot restores the armband's estimated rotation)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    settings: AlignmentSettings = AlignmentSettings()
    emg_columns: list[int] = Field(min_length=EMG_CHANNELS, max_length=EMG_CHANNELS)
    means: list[list[float]]
    class_counts: list[int]
    precision: list[list[float]]
    floor: float
    separation_nats: list[float] = Field(min_length=EMG_CHANNELS, max_length=EMG_CHANNELS)
    shift: int = Field(0, ge=0, lt=EMG_CHANNELS, description="electrodes turned back, in force")
    realignments: int = Field(0, ge=0)
    # The fit gate's per-tick level (armband_alignment); None: no gate (also every document
    # written before the gate existed).
    fit_level_nats: float | None = None

    @model_validator(mode="after")
    def _shapes(self) -> AlignmentDocument:
        check_class_statistics(
            "alignment ", EMG_CHANNELS, self.means, self.class_counts, "precision",
            self.precision,
        )  # fmt: skip
        return self

    def to_model(self, standardiser: Standardiser) -> AlignmentModel:
        counts = np.array(self.class_counts, dtype=np.float64)
        with np.errstate(divide="ignore"):
            log_priors = np.log(counts / counts.sum())
        return AlignmentModel(
            means=np.array(self.means, dtype=np.float64),
            precision=np.array(self.precision, dtype=np.float64),
            log_priors=log_priors,
            floor=self.floor,
            emg_columns=tuple(self.emg_columns),
            mean=np.asarray(standardiser.mean),
            scale=np.asarray(standardiser.scale),
            separation=np.array(self.separation_nats, dtype=np.float64),
            fit_level=-np.inf if self.fit_level_nats is None else self.fit_level_nats,
        )


def alignment_document(
    model: AlignmentModel, class_counts: list[int], settings: AlignmentSettings
) -> AlignmentDocument:
    return AlignmentDocument(
        settings=settings,
        emg_columns=list(model.emg_columns),
        means=model.means.tolist(),
        class_counts=class_counts,
        precision=model.precision.tolist(),
        floor=model.floor,
        separation_nats=model.separation.tolist(),
        fit_level_nats=float(model.fit_level) if np.isfinite(model.fit_level) else None,
    )


class TrackingDocument(BaseModel):
    """The class-mean tracker of tracking-dssm: its settings and its state as of this model
    version (``class_tracking.ClassTracker``); ``offset`` is the one the learners carry."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    settings: TrackingSettings = TrackingSettings()
    counts: list[float] = Field(default_factory=lambda: [0.0] * 3, min_length=3, max_length=3)
    sums: list[list[float]] | None = None  # None: nothing tracked yet
    means: list[list[float]] | None = None
    offset: list[list[float]] | None = None
    fit_gain_nats: float | None = None
    updates: int = Field(0, ge=0)

    def state(self) -> dict[str, Any]:
        """The tracker's ``restore`` state (an empty block: it starts on the next tick)."""
        zeros = np.zeros((3, EMG_CHANNELS)).tolist()
        return {
            "counts": self.counts,
            "sums": self.sums or zeros,
            "means": self.means,
            "fit_gain": self.fit_gain_nats,
            "served": self.offset or zeros,
            "updates": self.updates,
        }


def tracking_document(tracker: ClassTracker) -> TrackingDocument:
    return TrackingDocument(
        settings=tracker.settings,
        counts=tracker.counts.tolist(),
        sums=tracker.sums.tolist(),
        means=tracker.means.tolist(),
        offset=tracker.served.tolist(),
        fit_gain_nats=tracker.fit_gain,
        updates=tracker.updates,
    )


class ModelDocument(BaseModel):
    """What ``orthosis train -o model.json`` writes and every service loads."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    format: Literal["orthosis-model"] = MODEL_FORMAT
    format_version: Literal[1, 2, 3] = MODEL_FORMAT_VERSION
    method: Method
    model_version: int = Field(0, ge=0)
    oracle_updates: int = Field(0, ge=0)
    feature_names: list[str] = Field(min_length=1)
    standardiser: StandardiserDocument
    learners: list[LearnerDocument] = Field(min_length=1)
    algorithm: AlgorithmConfig = AlgorithmConfig()
    training: dict[str, Any] = Field(default_factory=dict)
    alignment: AlignmentDocument | None = None
    tracking: TrackingDocument | None = None

    @model_validator(mode="after")
    def _consistent(self) -> ModelDocument:
        d = len(self.feature_names)
        if (self.method in ALIGNED_METHODS) != (self.alignment is not None):
            raise ValueError(
                "an alignment block goes with methods aligned-dssm and tracking-dssm, and only "
                "with them"
            )
        if (self.method == "tracking-dssm") != (self.tracking is not None):
            raise ValueError("a tracking block goes with method tracking-dssm, and only with it")
        if self.tracking is not None and self.format_version < TRACKING_FORMAT_VERSION:
            raise ValueError(f"tracking needs format_version {TRACKING_FORMAT_VERSION}")
        if self.alignment is not None:
            if self.format_version < ALIGNED_FORMAT_VERSION:
                raise ValueError(f"alignment needs format_version {ALIGNED_FORMAT_VERSION}")
            if min(self.alignment.emg_columns) < 0 or max(self.alignment.emg_columns) >= d:
                raise ValueError(f"alignment emg_columns must lie in 0..{d - 1}")
        unknown = [name for name in self.feature_names if name not in ALL_FEATURE_NAMES]
        if unknown:
            raise ValueError(f"unknown feature names {unknown}")
        if len(self.standardiser.mean) != d or len(self.standardiser.scale) != d:
            raise ValueError(f"standardiser must have {d} means and scales")
        for index, learner in enumerate(self.learners):
            if min(learner.features) < 0 or max(learner.features) >= d:
                raise ValueError(f"learner {index} uses features outside 0..{d - 1}")
        return self


class Model:
    """A loaded model: the document plus its arrays, ready for the engines."""

    def __init__(self, document: ModelDocument) -> None:
        self.document = document
        self.ensemble = ensemble_from_documents(document.learners)
        self.standardiser = Standardiser(
            mean=np.array(document.standardiser.mean, dtype=np.float64),
            scale=np.array(document.standardiser.scale, dtype=np.float64),
        )

    @property
    def feature_names(self) -> tuple[str, ...]:
        return tuple(self.document.feature_names)

    @property
    def version(self) -> int:
        return self.document.model_version

    @property
    def alignment(self) -> AlignmentModel | None:
        """The armband re-alignment model (aligned-dssm), None for the paper's methods."""
        document = self.document.alignment
        return None if document is None else document.to_model(self.standardiser)

    @property
    def alignment_shift(self) -> int:
        """Electrodes the features are turned back by before the ensemble (0: as calibrated)."""
        document = self.document.alignment
        return 0 if document is None else document.shift

    def new_aligner(self) -> ArmbandAligner | None:
        """A fresh re-alignment detector at the model's shift in force (None: not aligned-dssm)."""
        document = self.document.alignment
        if document is None:
            return None
        return ArmbandAligner(
            document.to_model(self.standardiser), document.settings, document.shift
        )

    def new_tracker(self) -> ClassTracker | None:
        """The class-mean tracker in the state of this version (None: not tracking-dssm)."""
        document, alignment = self.document.tracking, self.alignment
        if document is None or alignment is None:
            return None
        tracker = ClassTracker(alignment, document.settings)
        if document.means is not None:
            tracker.restore(document.state())
        return tracker

    def with_update(
        self,
        ensemble: Ensemble,
        *,
        oracle_updates: int,
        shift: int,
        realignments: int,
        tracking: TrackingDocument | None = None,
    ) -> Model:
        """The next model version after an oracle update, a re-alignment and/or a class-mean
        update (``tracking``: the tracker's state now; None keeps the document's)."""
        update: dict[str, Any] = {
            "learners": ensemble_to_documents(ensemble),
            "model_version": self.document.model_version + 1,
            "oracle_updates": oracle_updates,
        }
        if self.document.alignment is not None:
            update["alignment"] = self.document.alignment.model_copy(
                update={"shift": shift, "realignments": realignments}
            )
        if tracking is not None and self.document.tracking is not None:
            update["tracking"] = tracking
        return Model(self.document.model_copy(update=update))

    def to_json(self) -> str:
        return self.document.model_dump_json(indent=1)


def build_model(
    *,
    method: Method,
    feature_names: tuple[str, ...],
    standardiser: Standardiser,
    ensemble: Ensemble,
    algorithm: AlgorithmConfig,
    training: dict[str, Any],
    alignment: AlignmentDocument | None = None,
    tracking: TrackingDocument | None = None,
) -> Model:
    version: Literal[1, 2, 3] = MODEL_FORMAT_VERSION
    if tracking is not None:
        version = TRACKING_FORMAT_VERSION
    elif alignment is not None:
        version = ALIGNED_FORMAT_VERSION
    return Model(
        ModelDocument(
            format_version=version,
            alignment=alignment,
            tracking=tracking,
            method=method,
            feature_names=list(feature_names),
            standardiser=StandardiserDocument(
                mean=standardiser.mean.tolist(), scale=standardiser.scale.tolist()
            ),
            learners=ensemble_to_documents(ensemble),
            algorithm=algorithm,
            training=training,
        )
    )


def model_from_dict(data: dict[str, Any]) -> Model:
    """Validate a parsed JSON model document; raise ``ModelFormatError`` naming the fault."""
    if data.get("format") != MODEL_FORMAT:
        raise ModelFormatError(f"not an orthosis model (format {data.get('format')!r})")
    if data.get("format_version") not in READABLE_FORMAT_VERSIONS:
        raise ModelFormatError(
            f"model format version {data.get('format_version')!r} is not supported "
            f"(this software reads versions {', '.join(map(str, READABLE_FORMAT_VERSIONS))})"
        )
    try:
        return Model(ModelDocument.model_validate(data))
    except ValidationError as error:
        first = error.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "<document>"
        raise ModelFormatError(f"model field {where!r}: {first['msg']}") from None


def load_model(path: Path) -> Model:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ModelFormatError(f"{path}: cannot read a JSON model: {error}") from None
    if not isinstance(data, dict):
        raise ModelFormatError(f"{path}: a model is a JSON object")
    try:
        return model_from_dict(data)
    except ModelFormatError as error:
        raise ModelFormatError(f"{path}: {error}") from None


def save_model(model: Model, path: Path) -> None:
    """Write atomically: a crash never leaves half a model behind."""
    temporary = path.with_suffix(path.suffix + ".tmp")
    temporary.write_text(model.to_json())
    temporary.replace(path)
