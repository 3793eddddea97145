"""The per-sample streaming engine: one ``step`` per device per 100 Hz tick, with explicit,
serialisable state. The live services run it; ``batch`` is its vectorised twin.

``InferenceState`` is what the inference service holds (median-filter history, previous
intent and command); ``OracleState`` is what the oracle / updater holds (per-learner buffers).
``DeviceStream`` composes both exactly as the paper runs them in one loop, behind the armband
re-alignment of aligned-dssm when it is given one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from orthosis.algorithm.algorithm_config import AlgorithmConfig, OracleSettings
from orthosis.algorithm.armband_alignment import ArmbandAligner, Realignment
from orthosis.algorithm.class_tracking import ClassTracker, MeanUpdate, shift_learner_means
from orthosis.algorithm.ensemble import NO_LABEL, Ensemble, oracle_labels
from orthosis.algorithm.learner_document import (
    LearnerDocument,
    ensemble_from_documents,
    ensemble_to_documents,
)
from orthosis.algorithm.linear_discriminant import update
from orthosis.array_types import FloatArray
from orthosis.errors import InvalidInputError
from orthosis.intents import (
    INITIAL_INTENT,
    INITIAL_MOTOR_COMMAND,
    N_CLASSES,
    Intent,
    MotorCommand,
    next_motor_command,
)
from orthosis.kernels.step_kernels import decide_tick, filter_tick, shifted_scores


@dataclass(frozen=True)
class TickOutput:
    """Everything one tick produces. ``filtered`` (η, 3), ``entropies`` (η,), ``ensemble`` (3,)."""

    tick: int
    filtered: FloatArray
    entropies: FloatArray
    ensemble: FloatArray
    intent: Intent
    command: MotorCommand


def trailing_median(window: FloatArray) -> FloatArray:
    """``np.median(window, axis=-1)``, bit for bit, at a fraction of its cost on one tick's
    small window (np.median's generic machinery was a sixth of live inference): the middle
    of the sorted window, or for an even length the mean of the two middle values computed
    as np.median does, ``(a + b) / 2``; NaN wherever the window holds one."""
    n = window.shape[-1]
    ordered = np.sort(window, axis=-1)
    half = n // 2
    if n % 2:
        median: FloatArray = ordered[..., half]
    else:
        median = (ordered[..., half - 1] + ordered[..., half]) / 2
    # np.sort puts NaN last, where np.median would answer NaN.
    return np.where(np.isnan(ordered[..., -1]), np.nan, median)


class InferenceState:
    """Median-filter history and hold-previous state of one device's ensemble."""

    def __init__(self, ensemble: Ensemble, config: AlgorithmConfig) -> None:
        self.window = config.median_window_samples
        self.history = np.zeros((ensemble.size, N_CLASSES, self.window))
        self.filled = 0
        self.position = 0
        self.tick = 0
        self.intent = INITIAL_INTENT
        self.command = INITIAL_MOTOR_COMMAND
        self.ensemble = ensemble
        self._regularisation = config.covariance_regularisation
        self._stacked = ensemble.stacked(self._regularisation)
        self._window = np.empty(self.window)  # filter_tick's scratch

    def adopt(self, ensemble: Ensemble) -> None:
        """Swap in an updated ensemble between ticks; the raw history stays, as in the paper."""
        if ensemble.subsets != self.ensemble.subsets:
            raise InvalidInputError(
                "an updated model must keep the ensemble's feature subsets; "
                f"got {ensemble.subsets}, running {self.ensemble.subsets}"
            )
        self.ensemble = ensemble
        self._stacked = ensemble.stacked(self._regularisation)

    def step(self, features: FloatArray, config: AlgorithmConfig) -> TickOutput:
        """One tick on the standardised feature vector ``features`` (d,): the numpy kernels
        of ``ensemble`` on one column (``learner_probabilities``, ``trailing_median``,
        ``entropy``, ``combine``, ``threshold_intents``), compiled (``step_kernels``)."""
        stacked, shape = self._stacked, self.history.shape[:2]
        scores = np.empty(shape)
        shifted_scores(stacked.weights, stacked.intercepts, stacked.used, features, scores)
        np.exp(scores, out=scores)
        self.filled = min(self.filled + 1, self.window)
        filtered, logarithms = np.empty(shape), np.empty(shape)
        filter_tick(
            scores, self.history, self.position, self.filled, self._window, filtered, logarithms
        )
        self.position = (self.position + 1) % self.window
        np.log(logarithms, out=logarithms)
        entropies, ensemble = np.empty(shape[0]), np.empty(N_CLASSES)
        thresholds = np.array(config.thresholds.as_tuple())
        correction = config.oracle.correction_entropy
        intent = Intent(
            decide_tick(
                filtered, logarithms, correction, thresholds, int(self.intent), entropies, ensemble
            )
        )
        self.intent = intent
        self.command = next_motor_command(intent, self.command)
        output = TickOutput(
            tick=self.tick,
            filtered=filtered,
            entropies=entropies,
            ensemble=ensemble,
            intent=intent,
            command=self.command,
        )
        self.tick += 1
        return output

    def to_dict(self) -> dict[str, Any]:
        # The ring is stored in its own order with the write position, so a restore continues
        # bit-identically (the median ignores order, but the next overwrite does not).
        return {
            "window": self.window,
            "history": self.history.tolist(),
            "filled": self.filled,
            "position": self.position,
            "tick": self.tick,
            "intent": int(self.intent),
            "command": int(self.command),
            "learners": [doc.model_dump() for doc in ensemble_to_documents(self.ensemble)],
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], config: AlgorithmConfig) -> InferenceState:
        ensemble = ensemble_from_documents(
            [LearnerDocument.model_validate(doc) for doc in data["learners"]]
        )
        state = cls(ensemble, config)
        history = np.array(data["history"], dtype=np.float64)
        if history.shape != state.history.shape:
            raise InvalidInputError(
                f"inference state history has shape {history.shape}, expected {state.history.shape}"
            )
        state.history = history
        state.filled = int(data["filled"])
        state.position = int(data["position"])
        state.tick = int(data["tick"])
        state.intent = Intent(data["intent"])
        state.command = MotorCommand(data["command"])
        return state


@dataclass
class OracleState:
    """Per-learner buffers Xⁱ of oracle-labelled samples and the count of updates so far."""

    n_learners: int
    features: list[list[FloatArray]] = field(default_factory=list)
    labels: list[list[int]] = field(default_factory=list)
    oracle_updates: int = 0

    def __post_init__(self) -> None:
        if not self.features:
            self.features = [[] for _ in range(self.n_learners)]
            self.labels = [[] for _ in range(self.n_learners)]

    @property
    def pooled(self) -> int:
        return sum(len(buffer) for buffer in self.labels)

    def observe(
        self,
        ensemble: Ensemble,
        features: FloatArray,
        filtered: FloatArray,
        entropies: FloatArray,
        settings: OracleSettings,
    ) -> Ensemble | None:
        """Label this tick for the unconfident learners; at ``pool_size`` return the updated
        ensemble (every learner updated with its own buffer, in order) and empty the buffers.

        ``features`` (d,) standardised, ``filtered`` (η, 3), ``entropies`` (η,).
        """
        agreed, unconfident = oracle_labels(
            filtered[:, :, None],
            entropies[:, None],
            settings.confident_entropy,
            settings.unconfident_entropy,
        )
        label = int(agreed[0])
        if label == NO_LABEL:
            return None
        for i in np.flatnonzero(unconfident[:, 0]):
            self.features[i].append(features[list(ensemble.subsets[i])])
            self.labels[i].append(label)
        if self.pooled < settings.pool_size:
            return None
        return self.flush(ensemble)

    def flush(self, ensemble: Ensemble) -> Ensemble:
        learners = tuple(
            update(learner, np.array(self.features[i]), np.array(self.labels[i], dtype=np.int64))
            if self.labels[i]
            else learner
            for i, learner in enumerate(ensemble.learners)
        )
        self.features = [[] for _ in range(self.n_learners)]
        self.labels = [[] for _ in range(self.n_learners)]
        self.oracle_updates += 1
        return Ensemble(subsets=ensemble.subsets, learners=learners)

    def to_dict(self) -> dict[str, Any]:
        return {
            "n_learners": self.n_learners,
            "features": [[row.tolist() for row in buffer] for buffer in self.features],
            "labels": self.labels,
            "oracle_updates": self.oracle_updates,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> OracleState:
        return cls(
            n_learners=int(data["n_learners"]),
            features=[[np.array(row, dtype=np.float64) for row in b] for b in data["features"]],
            labels=[[int(v) for v in buffer] for buffer in data["labels"]],
            oracle_updates=int(data["oracle_updates"]),
        )


class DeviceStream:
    """Inference plus oracle for one device, in one process: the reference per-sample engine.

    With an ``aligner`` (aligned-dssm) each tick's standardised features are first turned by
    the shift in force; the ensemble and the oracle see the turned features, and the aligner
    scores them too, so a re-alignment takes effect from the next tick — as a model update.
    With a ``tracker`` (tracking-dssm) the class-mean tracker then sees the same features, and
    the learners' means move by its change from the next tick, after any oracle update.
    """

    def __init__(
        self,
        ensemble: Ensemble,
        config: AlgorithmConfig,
        aligner: ArmbandAligner | None = None,
        tracker: ClassTracker | None = None,
    ) -> None:
        self.config = config
        self.inference = InferenceState(ensemble, config)
        self.oracle = OracleState(ensemble.size)
        self.aligner = aligner
        self.tracker = tracker
        self.realignments: list[Realignment] = []
        self.mean_updates: list[MeanUpdate] = []

    def step(self, features: FloatArray) -> TickOutput:
        if self.aligner is not None:
            features = self.aligner.align(features)
        output = self.inference.step(features, self.config)
        if self.config.adapt:
            updated = self.oracle.observe(
                self.inference.ensemble,
                features,
                output.filtered,
                output.entropies,
                self.config.oracle,
            )
            if updated is not None:
                self.inference.adopt(updated)
        if self.aligner is not None:
            realignment = self.aligner.observe(features)
            if realignment is not None:
                self.realignments.append(realignment)
        if self.tracker is not None:
            mean_update = self.tracker.observe(features)
            if mean_update is not None:
                self.mean_updates.append(mean_update)
                self.inference.adopt(
                    shift_learner_means(
                        self.inference.ensemble,
                        mean_update.change,
                        self.tracker.model.emg_columns,
                    )
                )
        return output

    def to_dict(self) -> dict[str, Any]:
        state = {"inference": self.inference.to_dict(), "oracle": self.oracle.to_dict()}
        if self.aligner is not None:
            state["aligner"] = self.aligner.to_dict()
        if self.tracker is not None:
            state["tracker"] = self.tracker.to_dict()
        return state

    @classmethod
    def from_dict(
        cls,
        data: dict[str, Any],
        config: AlgorithmConfig,
        aligner: ArmbandAligner | None = None,
        tracker: ClassTracker | None = None,
    ) -> DeviceStream:
        """Restore; ``aligner`` and ``tracker`` (their models and settings) are given by the
        caller, their state comes from ``data``."""
        inference = InferenceState.from_dict(data["inference"], config)
        if (aligner is None) != ("aligner" not in data):
            raise InvalidInputError(
                "stream state and restore disagree on the armband aligner: state "
                f"{'has' if 'aligner' in data else 'lacks'} one, "
                f"{'none' if aligner is None else 'one'} given"
            )
        if (tracker is None) != ("tracker" not in data):
            raise InvalidInputError(
                "stream state and restore disagree on the class tracker: state "
                f"{'has' if 'tracker' in data else 'lacks'} one, "
                f"{'none' if tracker is None else 'one'} given"
            )
        stream = cls(inference.ensemble, config, aligner, tracker)
        stream.inference = inference
        stream.oracle = OracleState.from_dict(data["oracle"])
        if aligner is not None:
            aligner.restore(data["aligner"])
        if tracker is not None:
            tracker.restore(data["tracker"])
        return stream
