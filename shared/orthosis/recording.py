"""A labelled (or unlabelled) recording on the 100 Hz tick grid: the common currency of
dataset loaders, the feature stage, the engines and the evaluator."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

# The full feature vector x_t of the paper, in its order; a recording holds the present subset.
ALL_FEATURE_NAMES: tuple[str, ...] = (
    "e1", "e2", "e3", "e4", "e5", "e6", "e7", "e8", "motor", "d_joint", "d_pressure",
)  # fmt: skip
EMG_FEATURE_NAMES: tuple[str, ...] = ALL_FEATURE_NAMES[:8]


@dataclass(frozen=True)
class Recording:
    """Unstandardised features on consecutive 100 Hz ticks.

    ``tick_time_ns`` (n,) int64 sensor time of each tick; ``features`` (n, d) float64 in the
    order of ``feature_names`` (a subsequence of ``ALL_FEATURE_NAMES``); ``labels`` (n,) int8
    ground-truth intents (``Intent`` codes) or None when unlabelled.
    """

    name: str
    tick_time_ns: NDArray[np.int64]
    features: NDArray[np.float64]
    feature_names: tuple[str, ...]
    labels: NDArray[np.int8] | None

    def __post_init__(self) -> None:
        n = self.tick_time_ns.shape[0]
        if self.features.shape != (n, len(self.feature_names)):
            raise ValueError(
                f"recording {self.name!r}: features shape {self.features.shape} does not match "
                f"{n} ticks x {len(self.feature_names)} feature names"
            )
        if self.labels is not None and self.labels.shape != (n,):
            raise ValueError(f"recording {self.name!r}: labels shape {self.labels.shape} != ({n},)")

    @property
    def n_ticks(self) -> int:
        return int(self.tick_time_ns.shape[0])

    def emg_columns(self) -> list[int]:
        """Indices of the EMG features in ``feature_names``."""
        return [i for i, name in enumerate(self.feature_names) if name in EMG_FEATURE_NAMES]
