"""Z-score standardisation of feature vectors with statistics fitted on labelled training data
(paper, Sec. IV), as an immutable, JSON-serialisable value."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from orthosis.errors import InvalidInputError, ModelFormatError

_FIELDS = ("mean", "scale")


@dataclass(frozen=True, eq=False)
class Standardiser:
    """``transform(x) = (x - mean) / scale`` per feature.

    ``mean`` (d,) and ``scale`` (d,) are float64, finite, ``scale > 0``; both are stored as
    read-only copies so a fitted standardiser cannot change under its users.
    """

    mean: NDArray[np.float64]
    scale: NDArray[np.float64]

    def __post_init__(self) -> None:
        mean = np.array(self.mean, dtype=np.float64)
        scale = np.array(self.scale, dtype=np.float64)
        if mean.ndim != 1 or mean.shape[0] == 0:
            raise ValueError(f"standardiser mean must have shape (d,), d >= 1, got {mean.shape}")
        if scale.shape != mean.shape:
            raise ValueError(f"standardiser scale shape {scale.shape} != mean shape {mean.shape}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(scale))):
            raise ValueError("standardiser mean and scale must be finite")
        if not np.all(scale > 0.0):
            raise ValueError(f"standardiser scale must be > 0, got {scale.tolist()}")
        mean.setflags(write=False)
        scale.setflags(write=False)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "scale", scale)

    @property
    def n_features(self) -> int:
        return int(self.mean.shape[0])

    @classmethod
    def fit(cls, features: ArrayLike) -> Standardiser:
        """Fit on training features (n, d), n >= 1: per-column mean and population std (ddof 0,
        as scikit-learn's StandardScaler)."""
        x = np.asarray(features, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] == 0 or x.shape[1] == 0:
            raise InvalidInputError(
                f"standardiser: training features must have shape (n, d) with n, d >= 1, "
                f"got {x.shape}"
            )
        if not np.all(np.isfinite(x)):
            row, col = np.argwhere(~np.isfinite(x))[0]
            raise InvalidInputError(
                f"standardiser: training features row {row}, column {col} is {float(x[row, col])}"
            )
        mean = x.mean(axis=0)
        scale = x.std(axis=0)
        # A column that never varies in the training data (say the motor held still during
        # calibration) has std 0: dividing by it would turn every later value into ±inf or
        # NaN and poison the LDA. Scale 1 keeps it finite (0 on the training data, the raw
        # deviation afterwards). Constancy is tested by exact equality because the mean of
        # n equal floats can be an ulp off and give a spurious std of ~1e-17; the mean is
        # then the column's value, so the training data maps to exactly 0. A std below
        # scikit-learn's floor of 10·eps (rounding noise, or underflow to 0) counts as zero.
        constant = np.all(x == x[0], axis=0)
        mean[constant] = x[0, constant]
        scale[constant | (scale < 10 * np.finfo(np.float64).eps)] = 1.0
        return cls(mean=mean, scale=scale)

    def transform(self, features: ArrayLike) -> NDArray[np.float64]:
        """Standardise (n, d) or (d,) features into a new float64 array of the same shape."""
        x = np.asarray(features, dtype=np.float64)
        if x.ndim not in (1, 2) or x.shape[-1] != self.n_features:
            raise InvalidInputError(
                f"standardiser: features of shape {x.shape} do not have {self.n_features} columns"
            )
        if not np.all(np.isfinite(x)):
            raise InvalidInputError(
                f"standardiser: features contain a non-finite value {float(x[~np.isfinite(x)][0])}"
            )
        result: NDArray[np.float64] = (x - self.mean) / self.scale
        return result

    def to_dict(self) -> dict[str, list[float]]:
        """JSON-able document; floats round-trip exactly through ``json``."""
        return {"mean": self.mean.tolist(), "scale": self.scale.tolist()}

    @classmethod
    def from_dict(cls, document: Mapping[str, Any]) -> Standardiser:
        """Inverse of ``to_dict``; raises ``ModelFormatError`` naming the offending field."""
        if not isinstance(document, Mapping):
            raise ModelFormatError(
                f"standardiser: expected an object, got {type(document).__name__}"
            )
        unknown = sorted(set(document) - set(_FIELDS))
        if unknown:
            raise ModelFormatError(f"standardiser: unknown field {unknown[0]!r}")
        mean = _float_list(document, "mean")
        scale = _float_list(document, "scale")
        if len(scale) != len(mean):
            raise ModelFormatError(
                f"standardiser field 'scale': {len(scale)} values, but 'mean' has {len(mean)}"
            )
        bad = next((v for v in scale if v <= 0.0), None)
        if bad is not None:
            raise ModelFormatError(f"standardiser field 'scale': {bad!r} is not > 0")
        return cls(mean=np.array(mean), scale=np.array(scale))


def _float_list(document: Mapping[str, Any], field: str) -> list[float]:
    if field not in document:
        raise ModelFormatError(f"standardiser: missing field {field!r}")
    values = document[field]
    if not isinstance(values, list) or not values:
        raise ModelFormatError(f"standardiser field {field!r}: expected a non-empty list")
    for value in values:
        # bool is an int subclass; a true/false in a model file is a bug, not a number.
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ModelFormatError(f"standardiser field {field!r}: {value!r} is not a number")
        if not math.isfinite(value):
            raise ModelFormatError(f"standardiser field {field!r}: {value!r} is not finite")
    return [float(v) for v in values]
