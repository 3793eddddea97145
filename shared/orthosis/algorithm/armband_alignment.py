"""Unsupervised armband re-alignment (our method beyond the paper): detect that the EMG
armband sits rotated by whole electrodes relative to calibration, from unlabelled data, and
undo the rotation before the ensemble sees the features.

The calibration recording fits a three-class Gaussian model with a shared covariance on the
standardised EMG channels (the generative model behind LDA). Every ``block_ticks`` ticks the
block's features are scored under that model for each of the 8 circular channel shifts
relative to the shift in force; a CUSUM of the per-tick log-likelihood ratios, less an
allowance per tick, triggers a re-alignment when one shift beats the current one by
``threshold_nats``. Only whole-electrode shifts are candidates: a permutation preserves
volume, so likelihoods of different candidates are comparable, and interpolating between
electrodes blurs the activation pattern the classifier was trained on (docs/results.md).
A shift under which the calibration's own pattern looks almost the same (a symmetric
pattern: open on electrodes 1-4 and close on 5-8, turned by 4) cannot be told from no shift
without labels, so a shift whose calibration separation is below ``min_separation_nats`` per
tick is never a candidate.

A *fit gate* keeps drift that is not a rotation (a new day, a limb position: the pattern's
shape and gain change) from being taken for one: a real turn, undone, restores the
calibration's own fit, while a shape or gain change fits no shift that well. So a candidate
gathers evidence only while its smoothed fit (an exponential average over blocks of its
per-tick log-likelihood) is within ``fit_margin`` calibration spreads of the calibration's
median block (spread: median less the 5 % quantile of the calibration's own blocks). The
way back to the calibration's orientation is never gated, so a wrong turn is not a trap.

Everything here is element-wise or acts on whole blocks of identical shape, so the streaming
twin (``ArmbandAligner.step``) and the batch function (``align_stream``) agree bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field
from scipy.special import logsumexp

from orthosis.array_types import FloatArray
from orthosis.errors import InvalidInputError
from orthosis.intents import N_CLASSES

EMG_CHANNELS = 8


class AlignmentSettings(BaseModel):
    """Detector constants. The defaults were chosen by ``orthosis study alignment``
    (``alignment_selection``): on MyoDisCo day 1 only, from no label beyond the calibration
    reps, never on the lab recordings; ``block_ticks`` and the ridge were fixed, not tuned."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    block_ticks: int = Field(50, ge=1, le=100_000, description="ticks scored together")
    floor_quantile: float = Field(
        0.01, gt=0.0, lt=1.0, description="per-tick log-likelihood floor, as a calibration quantile"
    )
    allowance_nats: float = Field(
        0.5, ge=0.0, description="per-tick advantage a shift must exceed to gather evidence"
    )
    threshold_nats: float = Field(400.0, gt=0.0, description="CUSUM level that re-aligns")
    covariance_ridge: float = Field(1e-3, ge=0.0, description="ridge on the shared covariance")
    min_separation_nats: float = Field(
        2.0, ge=0.0, description="per-tick calibration separation a candidate shift needs"
    )
    fit_margin: float | None = Field(
        0.5,
        gt=0.0,
        description="fit gate: how many calibration spreads below the calibration's median"
        " block a candidate's smoothed fit may lie (None: no gate)",
    )
    fit_smoothing: float = Field(
        0.1, gt=0.0, le=1.0, description="weight of the newest block in the smoothed fit"
    )


@dataclass(frozen=True, eq=False)
class AlignmentModel:
    """The calibration's activation model on standardised EMG: ``means`` (3, 8),
    ``precision`` (8, 8), ``log_priors`` (3,); ``floor`` the per-tick log-likelihood floor;
    ``emg_columns`` (8,) the EMG features' indices in the feature vector, electrode order;
    ``mean``/``scale`` (d,) the model's standardiser (to move between electrodes);
    ``separation`` (8,) the calibration's mean per-tick log-likelihood loss under each shift
    (0 for shift 0): how well that shift can be told from none."""

    means: FloatArray
    precision: FloatArray
    log_priors: FloatArray
    floor: float
    emg_columns: tuple[int, ...]
    mean: FloatArray
    scale: FloatArray
    separation: FloatArray
    fit_level: float = -np.inf  # per tick; -inf: no fit gate


FIT_SPREAD_QUANTILE = 0.05  # the calibration spread is its median block less this quantile


def calibration_block_means(
    model: AlignmentModel, standardised: FloatArray, block_ticks: int
) -> FloatArray:
    """Mean per-tick floored log-likelihood (blocks,) of the calibration's own whole blocks at
    shift 0: the fit the gate compares a candidate's with."""
    blocks = standardised.shape[0] // block_ticks
    return np.array(
        [
            block_evidence(model, standardised[b * block_ticks : (b + 1) * block_ticks])[0]
            / block_ticks
            for b in range(blocks)
        ],
        dtype=np.float64,
    )


def fit_gate_level(block_means: FloatArray, fit_margin: float | None) -> float:
    """The per-tick fit a candidate needs; -inf (never gates) when the gate is off or the
    calibration is shorter than one block."""
    if fit_margin is None or block_means.size == 0:
        return float(-np.inf)
    median = float(np.median(block_means))
    spread = median - float(np.quantile(block_means, FIT_SPREAD_QUANTILE))
    return median - fit_margin * spread


def gated_gain(
    evidence: FloatArray, smoothed_fit: FloatArray, fit_level: float, shift: int
) -> FloatArray:
    """One block's evidence (8,) for each relative shift against shift 0, with ``shift`` in
    force; a shift whose smoothed per-tick fit (8,) is below the gate's level may lose
    evidence, never gain it. The way back to the calibration's orientation is never gated:
    the gate guards against leaving it on a poor fit, and must not trap a wrong turn."""
    gain = evidence - evidence[0]
    open_ = smoothed_fit >= fit_level
    open_[(-shift) % EMG_CHANNELS] = True
    result: FloatArray = np.where(open_, gain, np.minimum(gain, 0.0))
    return result


def smooth_fit(
    previous: FloatArray | None, evidence: FloatArray, block_ticks: int, weight: float
) -> FloatArray:
    """The exponential average of per-tick fit (8,), started at the first block's."""
    current = evidence / block_ticks
    if previous is None:
        return current
    result: FloatArray = (1.0 - weight) * previous + weight * current
    return result


def fit_alignment_model(
    standardised: FloatArray,
    labels: NDArray[np.integer],
    emg_columns: tuple[int, ...],
    mean: FloatArray,
    scale: FloatArray,
    settings: AlignmentSettings,
) -> AlignmentModel:
    """Fit on the calibration's standardised features (n, d) and labels (n,)."""
    if len(emg_columns) != EMG_CHANNELS:
        raise InvalidInputError(
            f"armband alignment needs the {EMG_CHANNELS} EMG channels, the model has "
            f"{len(emg_columns)}"
        )
    emg = standardised[:, list(emg_columns)]
    present = [c for c in range(N_CLASSES) if np.any(labels == c)]
    if len(present) < 2:
        raise InvalidInputError("armband alignment needs at least two classes in calibration")
    means = np.zeros((N_CLASSES, EMG_CHANNELS))
    counts = np.zeros(N_CLASSES)
    for c in present:
        means[c] = emg[labels == c].mean(axis=0)
        counts[c] = np.count_nonzero(labels == c)
    residual = emg - means[np.asarray(labels, dtype=np.int64)]
    covariance = residual.T @ residual / emg.shape[0]
    covariance += settings.covariance_ridge * np.eye(EMG_CHANNELS)
    with np.errstate(divide="ignore"):
        log_priors = np.log(counts / counts.sum())
    model = AlignmentModel(
        means=means,
        precision=np.linalg.inv(covariance),
        log_priors=log_priors,
        floor=-np.inf,
        emg_columns=tuple(int(i) for i in emg_columns),
        mean=np.asarray(mean, dtype=np.float64),
        scale=np.asarray(scale, dtype=np.float64),
        separation=np.zeros(EMG_CHANNELS),
    )
    floor = float(np.quantile(log_likelihood(model, emg), settings.floor_quantile))
    floored = replace(model, floor=floor)
    per_shift = block_evidence(floored, standardised) / standardised.shape[0]
    separated = replace(floored, separation=per_shift[0] - per_shift)
    block_means = calibration_block_means(separated, standardised, settings.block_ticks)
    return replace(separated, fit_level=fit_gate_level(block_means, settings.fit_margin))


def log_likelihood(model: AlignmentModel, emg: FloatArray) -> FloatArray:
    """Mixture log-density (up to a constant) of standardised EMG rows (n, 8) → (n,)."""
    centred = emg[:, None, :] - model.means[None, :, :]  # (n, 3, 8)
    quadratic = np.einsum("nki,ij,nkj->nk", centred, model.precision, centred)
    result: FloatArray = logsumexp(model.log_priors[None, :] - 0.5 * quadratic, axis=1)
    return result


def shift_emg(model: AlignmentModel, features: FloatArray, shift: int) -> FloatArray:
    """Standardised features (..., d) as if the armband were turned back by ``shift``
    electrodes: electrode c reads what electrode (c − shift) mod 8 saw. Shift 0 returns the
    input unchanged (so a method that never re-aligns equals DSSM-partial bit for bit)."""
    if shift % EMG_CHANNELS == 0:
        return features
    columns = list(model.emg_columns)
    raw = features[..., columns] * model.scale[columns] + model.mean[columns]
    moved = np.roll(raw, shift, axis=-1)
    result = np.array(features, dtype=np.float64, copy=True)
    result[..., columns] = (moved - model.mean[columns]) / model.scale[columns]
    return result


def block_evidence(model: AlignmentModel, block: FloatArray) -> FloatArray:
    """Summed floored log-likelihood (8,) of a block of aligned features (m, d) for each
    further shift 0..7 relative to the one already applied."""
    columns = list(model.emg_columns)
    totals = np.empty(EMG_CHANNELS)
    for shift in range(EMG_CHANNELS):
        emg = shift_emg(model, block, shift)[:, columns]
        totals[shift] = float(np.sum(np.maximum(log_likelihood(model, emg), model.floor)))
    return totals


@dataclass(frozen=True)
class Realignment:
    """The detector moved the shift in force from ``previous_shift`` to ``shift`` after tick
    ``tick``, on ``evidence_nats`` of CUSUM evidence."""

    tick: int
    previous_shift: int
    shift: int
    evidence_nats: float


class ArmbandAligner:
    """Per-tick state: the shift in force, the CUSUM and the smoothed fit per relative shift,
    the block so far."""

    def __init__(self, model: AlignmentModel, settings: AlignmentSettings, shift: int = 0) -> None:
        self.model = model
        self.settings = settings
        self.shift = shift % EMG_CHANNELS
        self.cusum = np.zeros(EMG_CHANNELS)
        self.fit: FloatArray | None = None
        self.block: list[FloatArray] = []
        self.tick = 0

    def align(self, features: FloatArray) -> FloatArray:
        """Standardised features (d,) or (m, d) under the shift in force."""
        return shift_emg(self.model, features, self.shift)

    def observe(self, aligned: FloatArray) -> Realignment | None:
        """Take one tick's aligned features (d,); at the end of a block, update the CUSUM and
        return the re-alignment it triggers (in force from the next tick), if any."""
        self.block.append(np.array(aligned, dtype=np.float64))
        tick = self.tick
        self.tick += 1
        if len(self.block) < self.settings.block_ticks:
            return None
        evidence = block_evidence(self.model, np.array(self.block))
        self.block = []
        return self.accumulate(evidence, tick)

    def accumulate(self, evidence: FloatArray, tick: int) -> Realignment | None:
        """Fold one block's evidence (8,) into the CUSUM; re-align past the threshold."""
        size = self.settings.block_ticks
        self.fit = smooth_fit(self.fit, evidence, size, self.settings.fit_smoothing)
        gain = gated_gain(evidence, self.fit, self.model.fit_level, self.shift)
        self.cusum = np.maximum(0.0, self.cusum + gain - self.settings.allowance_nats * size)
        self.cusum[0] = 0.0
        self.cusum[self.model.separation < self.settings.min_separation_nats] = 0.0
        best = int(np.argmax(self.cusum))
        if self.cusum[best] <= self.settings.threshold_nats:
            return None
        event = Realignment(
            tick=tick,
            previous_shift=self.shift,
            shift=(self.shift + best) % EMG_CHANNELS,
            evidence_nats=float(self.cusum[best]),
        )
        self.shift = event.shift
        self.cusum = np.zeros(EMG_CHANNELS)
        self.fit = np.roll(self.fit, -best)  # relative to the new shift in force
        return event

    def to_dict(self) -> dict[str, Any]:
        return {
            "shift": self.shift,
            "cusum": self.cusum.tolist(),
            "fit": None if self.fit is None else self.fit.tolist(),
            "block": [row.tolist() for row in self.block],
            "tick": self.tick,
        }

    def restore(self, data: dict[str, Any]) -> None:
        self.shift = int(data["shift"]) % EMG_CHANNELS
        self.cusum = np.array(data["cusum"], dtype=np.float64)
        fit = data.get("fit")  # absent in snapshots taken before the fit gate
        self.fit = None if fit is None else np.array(fit, dtype=np.float64)
        self.block = [np.array(row, dtype=np.float64) for row in data["block"]]
        self.tick = int(data["tick"])


@dataclass(frozen=True)
class AlignedStream:
    """``features`` (n, d) as the ensemble sees them; ``shifts`` (n,) the shift in force at
    each tick; ``realignments`` in order."""

    features: FloatArray
    shifts: NDArray[np.int64]
    realignments: tuple[Realignment, ...]


def align_stream(
    model: AlignmentModel, settings: AlignmentSettings, standardised: FloatArray, shift: int = 0
) -> AlignedStream:
    """The batch twin of ``ArmbandAligner``: whole blocks of standardised features (n, d)."""
    n = standardised.shape[0]
    aligner = ArmbandAligner(model, settings, shift)
    out = np.empty_like(standardised, dtype=np.float64)
    shifts = np.empty(n, dtype=np.int64)
    events: list[Realignment] = []
    size = settings.block_ticks
    for start in range(0, n, size):
        stop = min(n, start + size)
        out[start:stop] = aligner.align(standardised[start:stop])
        shifts[start:stop] = aligner.shift
        if stop - start < size:
            break  # an incomplete last block is never scored, as in the per-tick engine
        event = aligner.accumulate(block_evidence(model, out[start:stop]), stop - 1)
        if event is not None:
            events.append(event)
    return AlignedStream(out, shifts, tuple(events))
