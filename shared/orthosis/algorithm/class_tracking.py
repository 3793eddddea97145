"""Unsupervised tracking of the class means (method tracking-dssm, ours): the ensemble's
class patterns follow the session, without labels, where the calibration no longer fits.

The calibration's activation model (``armband_alignment.AlignmentModel``: three class means
and one shared covariance on the standardised EMG channels, electrode order) is the starting
point. Every block of ticks the tracker runs one step of online expectation-maximisation on
the features as the ensemble saw them (after any armband re-alignment):

- each tick's class posteriors under the current means; ticks whose largest posterior is at
  most ``confidence`` are left out (a wrong soft label pulls the means toward a mixture);
- posterior-weighted counts and sums with exponential forgetting (``forgetting_ticks``), so
  the estimate follows a drift without being dragged back by the start of the session;
- the means: (sums + prior·calibration means) / (counts + prior), so a class seen little
  stays near its calibration pattern;
- a gate: the tracked means are *served* only while they explain the recent blocks better
  than the calibration's by ``gate_nats`` per tick (exponential average). Where the
  calibration still fits (no drift), nothing changes and the method equals aligned-dssm.

What is served is an offset per class (3, 8): every learner's class means move by it on the
EMG channels its subset holds; the shared covariances and the class counts stay. A new
offset is served when it differs from the one in force by more than ``update_tolerance`` in
some entry, and applies from the next tick, as a model update. The tracker reads only
features, never the ensemble's outputs, so it cannot teach the ensemble its own mistakes
directly; it can still follow wrong posteriors, which the prior and the gate limit.

The constants were chosen on a development split of the real data (``docs/results.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.special import logsumexp

from orthosis.algorithm.armband_alignment import EMG_CHANNELS, AlignmentModel
from orthosis.algorithm.ensemble import Ensemble
from orthosis.algorithm.linear_discriminant import LinearDiscriminant
from orthosis.array_types import FloatArray
from orthosis.errors import InvalidInputError
from orthosis.intents import N_CLASSES


class TrackingSettings(BaseModel):
    """The class-mean tracker's constants (``docs/algorithm.md``, "tracking-dssm")."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    block_ticks: int = Field(50, ge=1, description="ticks per EM step (0.5 s)")
    prior_ticks: float = Field(100.0, gt=0.0, description="pseudo-count of each calibration mean")
    forgetting_ticks: float = Field(3000.0, gt=0.0, description="time constant of the counts")
    confidence: float = Field(0.9, ge=0.0, lt=1.0, description="posterior a tick needs")
    gate_nats: float = Field(2.0, description="per-tick fit gain the tracked means need")
    gate_weight: float = Field(0.1, gt=0.0, le=1.0, description="weight of a block in the gate")
    update_tolerance: float = Field(0.05, ge=0.0, description="offset change worth a new model")


@dataclass(frozen=True)
class MeanUpdate:
    """The offset served from the tick after ``tick``: ``offset`` (3, 8), standardised units
    per class and electrode; ``fit_gain_nats`` the gate's per-tick average then; ``engaged``
    whether the tracked means are in force (False: back to the calibration's)."""

    tick: int
    offset: FloatArray
    change: FloatArray  # offset less the one in force before: what the learners move by
    fit_gain_nats: float
    engaged: bool


def _posteriors(
    means: FloatArray, precision: FloatArray, log_priors: FloatArray, emg: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Class posteriors (n, 3) and mixture log-density (n,) of EMG rows (n, 8).

    Element-wise sums in a fixed order, no einsum or matrix product: those may round
    differently with the arrays' memory alignment, and the per-sample and batch engines must
    agree to the bit."""
    centred = emg[:, None, :] - means[None, :, :]  # (n, 3, 8)
    quadratic = np.zeros(centred.shape[:2])
    for i in range(centred.shape[2]):
        for j in range(centred.shape[2]):
            quadratic += centred[:, :, i] * precision[i, j] * centred[:, :, j]
    scores = log_priors[None, :] - 0.5 * quadratic
    density: FloatArray = logsumexp(scores, axis=1)
    posteriors: FloatArray = np.exp(scores - density[:, None])
    return posteriors, density


class ClassTracker:
    """The per-tick tracker of one device: ``observe`` every tick's (aligned, standardised)
    features; at the end of each block it may return the offset to serve."""

    def __init__(self, model: AlignmentModel, settings: TrackingSettings) -> None:
        self.model = model
        self.settings = settings
        self.counts = np.zeros(N_CLASSES)
        self.sums = np.zeros((N_CLASSES, EMG_CHANNELS))
        self.means = np.array(model.means, dtype=np.float64)
        self.fit_gain: float | None = None
        self.served = np.zeros((N_CLASSES, EMG_CHANNELS))
        self.updates = 0
        self.block: list[FloatArray] = []
        self.tick = -1

    def observe(self, features: FloatArray) -> MeanUpdate | None:
        """One tick's features (d,), as the ensemble saw them."""
        self.tick += 1
        self.block.append(np.asarray(features, dtype=np.float64)[list(self.model.emg_columns)])
        if len(self.block) < self.settings.block_ticks:
            return None
        emg = np.array(self.block, order="C")
        self.block = []
        return self.step(emg, self.tick)

    def step(self, emg: FloatArray, tick: int) -> MeanUpdate | None:
        """One EM step on a whole block of row-major EMG rows (block, 8) ending at ``tick``."""
        settings, model = self.settings, self.model
        posteriors, _ = _posteriors(self.means, model.precision, model.log_priors, emg)
        posteriors = posteriors * (posteriors.max(axis=1) > settings.confidence)[:, None]
        decay = float(np.exp(-emg.shape[0] / settings.forgetting_ticks))
        self.counts = decay * self.counts + posteriors.sum(axis=0)
        weighted = np.stack([(posteriors[:, [c]] * emg).sum(axis=0) for c in range(N_CLASSES)])
        self.sums = decay * self.sums + weighted
        prior = settings.prior_ticks
        self.means = (self.sums + prior * model.means) / (self.counts[:, None] + prior)
        _, tracked = _posteriors(self.means, model.precision, model.log_priors, emg)
        _, calibrated = _posteriors(model.means, model.precision, model.log_priors, emg)
        gain = float(np.mean(tracked - calibrated))
        weight = settings.gate_weight
        previous = gain if self.fit_gain is None else self.fit_gain
        self.fit_gain = (1 - weight) * previous + weight * gain
        engaged = self.fit_gain > settings.gate_nats
        target = self.means - model.means if engaged else np.zeros_like(self.means)
        unchanged = not np.any(np.abs(target - self.served) > settings.update_tolerance)
        # Released, the calibration's means come back exactly, however small the offset was.
        if unchanged and (engaged or not np.any(self.served)):
            return None
        change = target - self.served
        self.served = target
        self.updates += 1
        return MeanUpdate(tick, target.copy(), change, self.fit_gain, engaged)

    def to_dict(self) -> dict[str, Any]:
        return {
            "counts": self.counts.tolist(),
            "sums": self.sums.tolist(),
            "means": self.means.tolist(),
            "fit_gain": self.fit_gain,
            "served": self.served.tolist(),
            "updates": self.updates,
            "block": [row.tolist() for row in self.block],
            "tick": self.tick,
        }

    def restore(self, data: dict[str, Any]) -> None:
        shapes = {"counts": (N_CLASSES,), "sums": (N_CLASSES, EMG_CHANNELS)}
        shapes |= {"means": (N_CLASSES, EMG_CHANNELS), "served": (N_CLASSES, EMG_CHANNELS)}
        arrays = {name: np.array(data[name], dtype=np.float64) for name in shapes}
        for name, shape in shapes.items():
            if arrays[name].shape != shape or not np.all(np.isfinite(arrays[name])):
                raise InvalidInputError(
                    f"class tracker state {name!r} must be finite with shape {shape}, "
                    f"got {arrays[name].shape}"
                )
        self.counts, self.sums = arrays["counts"], arrays["sums"]
        self.means, self.served = arrays["means"], arrays["served"]
        gain = data["fit_gain"]
        self.fit_gain = None if gain is None else float(gain)
        self.updates = int(data["updates"])
        self.block = [np.array(row, dtype=np.float64) for row in data.get("block", [])]
        self.tick = int(data.get("tick", -1))


def track_stream(tracker: ClassTracker, features: FloatArray) -> tuple[MeanUpdate, ...]:
    """The batch twin of ``observe`` over a whole stream of features (n, d) as the ensemble
    sees them: every update in order (an incomplete last block is never stepped)."""
    size = tracker.settings.block_ticks
    # Row-major, as ``observe`` stacks its rows: a sum over the ticks of a column-major block
    # runs pairwise in another order and rounds differently.
    emg = np.ascontiguousarray(
        np.asarray(features, dtype=np.float64)[:, list(tracker.model.emg_columns)]
    )
    updates = []
    for start in range(0, emg.shape[0] - size + 1, size):
        tracker.tick = start + size - 1
        update = tracker.step(emg[start : start + size], tracker.tick)
        if update is not None:
            updates.append(update)
    tracker.block = list(emg[emg.shape[0] - emg.shape[0] % size :])
    tracker.tick = emg.shape[0] - 1
    return tuple(updates)


def shift_learner_means(
    ensemble: Ensemble, change: FloatArray, emg_columns: tuple[int, ...]
) -> Ensemble:
    """Every learner's class means moved by ``change`` (3, 8) on the EMG channels of its
    subset (features that are not EMG do not move); covariances and counts stay."""
    electrode_of = {feature: e for e, feature in enumerate(emg_columns)}
    learners = []
    for subset, learner in zip(ensemble.subsets, ensemble.learners, strict=True):
        moved = np.zeros_like(learner.means)
        for j, feature in enumerate(subset):
            if feature in electrode_of:
                moved[:, j] = change[:, electrode_of[feature]]
        learners.append(
            LinearDiscriminant(
                means=learner.means + moved,
                class_counts=learner.class_counts,
                covariance=learner.covariance,
            )
        )
    return Ensemble(subsets=ensemble.subsets, learners=tuple(learners))
