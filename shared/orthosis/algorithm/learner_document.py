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
        d = len(self.features)
        if len(self.means) != N_CLASSES or any(len(row) != d for row in self.means):
            raise ValueError(f"means must be {N_CLASSES} x {d}")
        if len(self.class_counts) != N_CLASSES or min(self.class_counts) < 0:
            raise ValueError(f"class_counts must be {N_CLASSES} non-negative counts")
        if sum(self.class_counts) == 0:
            raise ValueError("class_counts are all zero: the learner was never trained")
        if len(self.covariance) != d or any(len(row) != d for row in self.covariance):
            raise ValueError(f"covariance must be {d} x {d}")
        return self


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
