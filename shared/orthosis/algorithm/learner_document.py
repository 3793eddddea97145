"""The serialisable form of an ensemble's learners (subset, class means, counts, pooled
covariance), shared by the engines' state documents and the model file."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from orthosis.algorithm.ensemble import Ensemble
from orthosis.algorithm.linear_discriminant import LinearDiscriminant
from orthosis.intents import N_CLASSES


class LearnerDocument(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    features: list[int] = Field(min_length=1)
    means: list[list[float]]
    class_counts: list[int]
    covariance: list[list[float]]

    @model_validator(mode="after")
    def _shapes(self) -> LearnerDocument:
        check_class_statistics(
            "", len(self.features), self.means, self.class_counts, "covariance",
            self.covariance, ": the learner was never trained",
        )  # fmt: skip
        return self


def check_class_statistics(
    prefix: str,
    width: int,
    means: list[list[float]],
    class_counts: list[int],
    square_name: str,
    square: list[list[float]],
    all_zero_note: str = "",
) -> None:
    """Class means (3, width), non-negative class counts (3,) not all zero, and a square
    (width, width) matrix (a covariance or a precision); ``ValueError`` naming which of them,
    prefixed with ``prefix``, is wrong."""
    if len(means) != N_CLASSES or any(len(row) != width for row in means):
        raise ValueError(f"{prefix}means must be {N_CLASSES} x {width}")
    if len(class_counts) != N_CLASSES or min(class_counts) < 0:
        raise ValueError(f"{prefix}class_counts must be {N_CLASSES} non-negative counts")
    if sum(class_counts) == 0:
        raise ValueError(f"{prefix}class_counts are all zero{all_zero_note}")
    if len(square) != width or any(len(row) != width for row in square):
        raise ValueError(f"{prefix}{square_name} must be {width} x {width}")


def ensemble_to_documents(ensemble: Ensemble) -> list[LearnerDocument]:
    return [
        LearnerDocument(
            features=list(subset),
            means=learner.means.tolist(),
            class_counts=learner.class_counts.tolist(),
            covariance=learner.covariance.tolist(),
        )
        for subset, learner in zip(ensemble.subsets, ensemble.learners, strict=True)
    ]


def ensemble_from_documents(documents: list[LearnerDocument]) -> Ensemble:
    return Ensemble(
        subsets=tuple(tuple(doc.features) for doc in documents),
        learners=tuple(
            LinearDiscriminant(
                means=np.array(doc.means, dtype=np.float64),
                class_counts=np.array(doc.class_counts, dtype=np.int64),
                covariance=np.array(doc.covariance, dtype=np.float64),
            )
            for doc in documents
        ),
    )
