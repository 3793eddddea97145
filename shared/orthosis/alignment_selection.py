"""Choosing the armband detector's constants without test labels and without the lab data:
on MyoDisCo day 1 (calibration reps 0-2, the held-out reps 3-9, which no study protocol tests
on), the detector must never re-align the armband as it was put on, and must find every
whole-electrode rotation applied to the held-out reps, as early as possible. No label is
read beyond the calibration reps.

Rotating the raw EMG by r electrodes and then turning it back by t is the same permutation
as turning the unrotated data by t + r, so the per-block evidence is computed once per
subject (for every absolute shift) and each rotation and each (allowance, threshold) pair is
simulated on it; the results equal ``align_stream`` up to rounding.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from orthosis.armband_alignment import EMG_CHANNELS, AlignmentSettings, block_evidence
from orthosis.datasets.recording_source import load_source
from orthosis.errors import InvalidInputError
from orthosis.methods import fit_alignment
from orthosis.model_file import AlignmentDocument
from orthosis.standardisation import Standardiser

FLOOR_QUANTILES = (0.01, 0.05, 0.2)
ALLOWANCES_NATS = (0.5, 1.0, 2.0, 4.0)
THRESHOLDS_NATS = (50.0, 100.0, 200.0, 400.0, 800.0)
CALIBRATION_REPS = "0-2"
HELD_OUT_REPS = "3-9"


@dataclass(frozen=True)
class SubjectEvidence:
    """Per-block evidence (blocks, 8) of one subject's held-out stream for every absolute
    shift, under one floor quantile."""

    subject: str
    floor_quantile: float
    evidence: NDArray[np.float64]
    separation: NDArray[np.float64]  # (8,) the calibration's per-tick separation per shift


@dataclass(frozen=True)
class Candidate:
    """One setting's outcome over all subjects and rotations: re-alignments on the unrotated
    streams (false alarms), rotated streams not locked on the right shift at the end, wrong
    switches on the way, and the mean ticks until the right shift was in force."""

    settings: AlignmentSettings
    false_alarms: int
    missed: int
    wrong_switches: int
    mean_delay_ticks: float

    @property
    def admissible(self) -> bool:
        return self.false_alarms == 0 and self.missed == 0 and self.wrong_switches == 0


def subject_evidence(subject_dir: Path, floor_quantile: float, block_ticks: int) -> SubjectEvidence:
    settings = AlignmentSettings(floor_quantile=floor_quantile, block_ticks=block_ticks)
    calibration = load_source(f"{subject_dir / 'day1'}#reps={CALIBRATION_REPS}")
    held_out = load_source(f"{subject_dir / 'day1'}#reps={HELD_OUT_REPS}")
    if calibration.labels is None:
        raise InvalidInputError(f"{calibration.name}: calibration needs labels")
    standardiser = Standardiser.fit(calibration.features)
    document: AlignmentDocument = fit_alignment(
        calibration, standardiser, standardiser.transform(calibration.features), settings
    )
    model = document.to_model(standardiser)
    features = standardiser.transform(held_out.features)  # the labels are never read
    blocks = features.shape[0] // block_ticks
    evidence = np.array(
        [
            block_evidence(model, features[b * block_ticks : (b + 1) * block_ticks])
            for b in range(blocks)
        ]
    )
    return SubjectEvidence(subject_dir.name, floor_quantile, evidence, model.separation)


def simulate(
    subject: SubjectEvidence, rotation: int, settings: AlignmentSettings
) -> list[tuple[int, int]]:
    """The CUSUM of ``ArmbandAligner.accumulate`` on a stream rotated by ``rotation``
    electrodes; returns (tick, shift) of every re-alignment."""
    evidence, block_ticks = subject.evidence, settings.block_ticks
    blocked = subject.separation < settings.min_separation_nats
    shift = 0
    cusum = np.zeros(EMG_CHANNELS)
    events = []
    allowance = settings.allowance_nats * block_ticks
    for block, row in enumerate(evidence):
        absolute = [(shift + j + rotation) % EMG_CHANNELS for j in range(EMG_CHANNELS)]
        gain = row[absolute] - row[absolute[0]]
        cusum = np.maximum(0.0, cusum + gain - allowance)
        cusum[0] = 0.0
        cusum[blocked] = 0.0
        best = int(np.argmax(cusum))
        if cusum[best] > settings.threshold_nats:
            shift = (shift + best) % EMG_CHANNELS
            events.append(((block + 1) * block_ticks - 1, shift))
            cusum = np.zeros(EMG_CHANNELS)
    return events


def evaluate_candidate(
    subjects: Sequence[SubjectEvidence], settings: AlignmentSettings
) -> Candidate:
    false_alarms = missed = wrong = 0
    delays: list[float] = []
    for subject in subjects:
        for rotation in range(EMG_CHANNELS):
            events = simulate(subject, rotation, settings)
            if rotation == 0:
                false_alarms += len(events)
                continue
            target = (-rotation) % EMG_CHANNELS
            if not events or events[-1][1] != target:
                missed += 1
                continue
            wrong += sum(1 for _, shift in events if shift != target)
            delays.append(float(next(tick for tick, shift in events if shift == target)))
    mean_delay = float(np.mean(delays)) if delays else float("inf")
    return Candidate(settings, false_alarms, missed, wrong, mean_delay)


def select(
    root: Path,
    *,
    block_ticks: int = AlignmentSettings().block_ticks,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[Candidate], Candidate | None]:
    """Every candidate of the grid, and the chosen one: the *stable* candidate with the
    shortest mean delay (ties: the larger threshold, then the larger allowance), where stable
    means admissible with its threshold and with twice its threshold (a setting that works
    only on a knife's edge of the grid would not survive new data). None when no candidate
    is stable."""
    folder = root / "myodisco"
    subject_dirs = sorted(child for child in folder.iterdir() if child.is_dir())
    candidates: list[Candidate] = []
    for quantile in FLOOR_QUANTILES:
        if progress is not None:
            progress(f"floor quantile {quantile}")
        evidence = [subject_evidence(d, quantile, block_ticks) for d in subject_dirs]
        for allowance, threshold in itertools.product(ALLOWANCES_NATS, THRESHOLDS_NATS):
            settings = AlignmentSettings(
                block_ticks=block_ticks,
                floor_quantile=quantile,
                allowance_nats=allowance,
                threshold_nats=threshold,
            )
            candidates.append(evaluate_candidate(evidence, settings))
    admissible = {
        (c.settings.floor_quantile, c.settings.allowance_nats, c.settings.threshold_nats)
        for c in candidates
        if c.admissible
    }
    stable = [
        c
        for c in candidates
        if (c.settings.floor_quantile, c.settings.allowance_nats, c.settings.threshold_nats)
        in admissible
        and (c.settings.floor_quantile, c.settings.allowance_nats, 2 * c.settings.threshold_nats)
        in admissible
    ]
    chosen = min(
        stable,
        key=lambda c: (c.mean_delay_ticks, -c.settings.threshold_nats, -c.settings.allowance_nats),
        default=None,
    )
    return candidates, chosen
