"""Choosing the armband detector's constants without test labels and without the lab data.

The selection set is MyoDisCo day 1: calibration reps 0-2, and the held-out reps 3-9, which
no study protocol tests on and whose armband is known not to be turned. On every held-out
stream the detector must never re-align, and on every stream turned by r = 1..7 electrodes
it must end on the right shift without a wrong switch on the way, as early as possible. No
label is read beyond the calibration reps. Optionally the synthetic subjects of ``orthosis
experiment`` join the set (calibration the abbreviated protocol, streams the complete test
recordings, whose simulated drift is everything but a whole-electrode turn); with them no
setting of the grid is admissible (docs/results.md), so the default leaves them out.

Rotating the raw EMG by r electrodes and then turning it back by t is the same permutation
as turning the unrotated data by t + r, so the per-block evidence is computed once per
subject (for every absolute shift) and each rotation and each (allowance, threshold) pair is
simulated on it; the results equal ``align_stream`` up to rounding.

The selection runs in two stages. Stage 1 chooses floor quantile, allowance and threshold
with the fit gate off, as before the gate existed. Stage 2 keeps those and chooses the fit
gate's margin. MyoDisCo day 1 holds turns but no other drift, so it can show what a gate
costs, not what it gains; the rule is therefore the *strictest* margin that is stable in the
sense of stage 1: admissible, and admissible still when made twice as strict (half the
margin), so that the turns pass the gate with room to spare.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from orthosis.algorithm.armband_alignment import (
    EMG_CHANNELS,
    AlignmentSettings,
    block_evidence,
    calibration_block_means,
    fit_gate_level,
    gated_gain,
    smooth_fit,
)
from orthosis.algorithm.methods import fit_alignment
from orthosis.algorithm.standardisation import Standardiser
from orthosis.datasets.recording_source import load_source
from orthosis.errors import InvalidInputError
from orthosis.model.model_file import AlignmentDocument
from orthosis.recording import Recording
from orthosis.studies.experiment import ExperimentConfig, simulate_subject

FLOOR_QUANTILES = (0.01, 0.05, 0.2)
ALLOWANCES_NATS = (0.5, 1.0, 2.0, 4.0, 8.0)
THRESHOLDS_NATS = (50.0, 100.0, 200.0, 400.0, 800.0, 1600.0, 3200.0)
CALIBRATION_REPS = "0-2"
HELD_OUT_REPS = "3-9"
FIT_MARGINS = (2.0, 1.0, 0.5, 0.25, 0.125)  # loose to strict, each half the one before


@dataclass(frozen=True)
class SubjectEvidence:
    """Per-block evidence (blocks, 8) of one held-out stream for every absolute shift, under
    one floor quantile."""

    subject: str
    floor_quantile: float
    evidence: NDArray[np.float64]
    separation: NDArray[np.float64]  # (8,) the calibration's per-tick separation per shift
    calibration_blocks: NDArray[np.float64]  # the calibration's own block means at shift 0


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


def stream_evidence(
    name: str,
    calibration: Recording,
    held_out: Sequence[Recording],
    floor_quantile: float,
    block_ticks: int,
) -> list[SubjectEvidence]:
    """Evidence of each held-out stream under the model of ``calibration``."""
    settings = AlignmentSettings(
        floor_quantile=floor_quantile, block_ticks=block_ticks, fit_margin=None
    )
    if calibration.labels is None:
        raise InvalidInputError(f"{calibration.name}: calibration needs labels")
    standardiser = Standardiser.fit(calibration.features)
    document: AlignmentDocument = fit_alignment(
        calibration, standardiser, standardiser.transform(calibration.features), settings
    )
    model = document.to_model(standardiser)
    calibration_blocks = calibration_block_means(
        model, standardiser.transform(calibration.features), block_ticks
    )
    out = []
    for stream in held_out:
        features = standardiser.transform(stream.features)  # the labels are never read
        blocks = features.shape[0] // block_ticks
        evidence = np.array(
            [
                block_evidence(model, features[b * block_ticks : (b + 1) * block_ticks])
                for b in range(blocks)
            ]
        )
        out.append(
            SubjectEvidence(name, floor_quantile, evidence, model.separation, calibration_blocks)
        )
    return out


def myodisco_streams(root: Path) -> list[tuple[str, Recording, list[Recording]]]:
    folder = root / "myodisco"
    if not folder.is_dir():
        return []
    return [
        (
            f"myodisco {d.name}",
            load_source(f"{d / 'day1'}#reps={CALIBRATION_REPS}"),
            [load_source(f"{d / 'day1'}#reps={HELD_OUT_REPS}")],
        )
        for d in sorted(child for child in folder.iterdir() if child.is_dir())
    ]


def synthetic_streams(config: ExperimentConfig) -> list[tuple[str, Recording, list[Recording]]]:
    out = []
    for index in range(config.subjects):
        data = simulate_subject(config, index)
        out.append((f"synthetic S{index + 1}", data.calibration, [t for t, _ in data.tests]))
    return out


def simulate(
    subject: SubjectEvidence, rotation: int, settings: AlignmentSettings
) -> list[tuple[int, int]]:
    """The CUSUM of ``ArmbandAligner.accumulate`` on a stream rotated by ``rotation``
    electrodes; returns (tick, shift) of every re-alignment."""
    evidence, block_ticks = subject.evidence, settings.block_ticks
    blocked = subject.separation < settings.min_separation_nats
    fit_level = fit_gate_level(subject.calibration_blocks, settings.fit_margin)
    fit = None  # the smoothed fit per *absolute* shift
    shift = 0
    cusum = np.zeros(EMG_CHANNELS)
    events = []
    allowance = settings.allowance_nats * block_ticks
    for block, row in enumerate(evidence):
        absolute = [(shift + j + rotation) % EMG_CHANNELS for j in range(EMG_CHANNELS)]
        fit = smooth_fit(fit, row, block_ticks, settings.fit_smoothing)
        gain = gated_gain(row[absolute], fit[absolute], fit_level, shift)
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
    synthetic: ExperimentConfig | None = None,
    block_ticks: int = AlignmentSettings().block_ticks,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[Candidate], Candidate | None]:
    """Every candidate of the grid, and the chosen one: the *stable* candidate with the
    shortest mean delay (ties: the larger threshold, then the larger allowance), where stable
    means admissible with its threshold and with twice its threshold (a setting that works
    only on a knife's edge of the grid would not survive new data). None when no candidate
    is stable. ``synthetic`` adds the streams of those synthetic subjects to MyoDisCo's."""
    sources = myodisco_streams(root)
    if synthetic is not None:
        if progress is not None:
            progress("simulating the synthetic subjects")
        sources += synthetic_streams(synthetic)
    candidates: list[Candidate] = []
    evidence_by_quantile: dict[float, list[SubjectEvidence]] = {}
    for quantile in FLOOR_QUANTILES:
        if progress is not None:
            progress(f"floor quantile {quantile}")
        evidence = [
            item
            for name, calibration, streams in sources
            for item in stream_evidence(name, calibration, streams, quantile, block_ticks)
        ]
        evidence_by_quantile[quantile] = evidence
        for allowance, threshold in itertools.product(ALLOWANCES_NATS, THRESHOLDS_NATS):
            settings = AlignmentSettings(
                block_ticks=block_ticks,
                floor_quantile=quantile,
                allowance_nats=allowance,
                threshold_nats=threshold,
                fit_margin=None,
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
    if chosen is None:
        return candidates, None
    if progress is not None:
        progress("fit gate")
    gates, gated = select_fit_margin(evidence_by_quantile[chosen.settings.floor_quantile], chosen)
    return candidates + gates, gated


def select_fit_margin(
    evidence: Sequence[SubjectEvidence], ungated: Candidate
) -> tuple[list[Candidate], Candidate]:
    """Stage 2: every fit margin of ``FIT_MARGINS`` with the stage-1 constants of ``ungated``,
    and the strictest margin admissible both as it is and halved; ``ungated`` (no gate)
    when no margin is."""
    candidates = [
        evaluate_candidate(evidence, ungated.settings.model_copy(update={"fit_margin": margin}))
        for margin in FIT_MARGINS
    ]
    chosen = ungated
    for looser, stricter in itertools.pairwise(candidates):
        if looser.admissible and stricter.admissible:
            chosen = looser
    return candidates, chosen
