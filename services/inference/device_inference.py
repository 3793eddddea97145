"""Inference for one device: its model, config, ``InferenceState``, oracle barrier, pending
ticks and publishers. Handlers run in the service's worker thread; ticks are processed only
in ``advance``, so model and config changes always fall between two ticks."""

from __future__ import annotations

import logging
import math
from collections import deque
from typing import Any

import numpy as np

from orthosis.algorithm.algorithm_config import AlgorithmConfig
from orthosis.algorithm.armband_alignment import AlignmentModel, shift_emg
from orthosis.algorithm.streaming import InferenceState
from orthosis.model.model_file import Model
from orthosis.model.model_lineage import ModelSwitch, model_fingerprint
from orthosis.wire import keys
from orthosis.wire.messages import (
    DeviceConfig,
    FeatureVector,
    IntentMessage,
    LearnerOutputs,
    ModelAnnouncement,
    OracleStatus,
)
from orthosis_services.bus import InputRejectedError, Precedence, Received
from orthosis_services.bus.acknowledgements import AcknowledgementPublisher
from orthosis_services.bus.device_runner import DeviceContext
from orthosis_services.bus.model_follower import Origin
from orthosis_services.bus.served_model import ModelDevice, is_newer_config
from orthosis_services.inference.oracle_barrier import OracleBarrier, Verdict

logger = logging.getLogger(__name__)

SERVICE = "inference"
MAX_PENDING_TICKS = 1024


def effective_algorithm(model: Model, config: DeviceConfig | None) -> AlgorithmConfig:
    """The model's own settings (config version 0), with a config's thresholds and oracle
    settings in place of the model's when one was applied."""
    algorithm = model.document.algorithm
    if config is None:
        return algorithm
    return algorithm.model_copy(update={"thresholds": config.thresholds, "oracle": config.oracle})


class DeviceInference(ModelDevice):
    """Everything of one device. ``advance`` processes the ticks the barrier lets through."""

    def __init__(
        self,
        context: DeviceContext,
        device: str,
        model: Model,
        barrier: OracleBarrier,
        *,
        query_config: bool,
    ) -> None:
        session, inbox = context.session, context.inbox
        self.config: DeviceConfig | None = None
        self.algorithm = effective_algorithm(model, None)
        self.state = InferenceState(model.ensemble, self.algorithm)
        # aligned-dssm: the features are turned by the model's armband shift before the
        # ensemble (the oracle decides the shift; it arrives with a new model version).
        self.alignment: AlignmentModel | None = model.alignment
        self.barrier = barrier
        self.pending: deque[FeatureVector] = deque()
        self._learners = context.stream_publisher(keys.learners(device), LearnerOutputs)
        self._intents = context.stream_publisher(keys.intent(device), IntentMessage)
        self._acks = AcknowledgementPublisher(session, SERVICE, device)
        super().__init__(context, device, model)
        # Config and oracle status before features when input queues up: they apply from
        # the next tick on.
        urgent = Precedence.URGENT
        configs = inbox.subscribe(
            keys.config(device), DeviceConfig, self.on_config, precedence=urgent
        )
        inbox.subscribe(keys.oracle_status(device), OracleStatus, self.on_status, precedence=urgent)
        inbox.subscribe(keys.features(device), FeatureVector, self.on_features)
        if query_config:
            context.query_config(device, configs)

    @property
    def config_version(self) -> int:
        return 0 if self.config is None else self.config.config_version

    def close(self) -> None:
        super().close()
        self._learners.close()
        self._intents.close()
        self._acks.close()

    # --- handlers (worker thread) -----------------------------------------------------------

    def on_features(self, received: Received[FeatureVector]) -> None:
        message = received.message
        expected = self.model.feature_names
        if len(message.features) != len(expected):
            raise InputRejectedError(
                "wrong_length",
                f"seq {message.seq}: {len(message.features)} features, the model of version "
                f"{self.model.version} takes {len(expected)} ({', '.join(expected)})",
            )
        if tuple(message.feature_names) != expected:
            raise InputRejectedError(
                "wrong_feature_names",
                f"seq {message.seq}: feature_names {message.feature_names} differ from the "
                f"model's {list(expected)}",
            )
        if len(self.pending) >= MAX_PENDING_TICKS:
            raise InputRejectedError(
                "backlog_full",
                f"seq {message.seq}: {len(self.pending)} ticks already wait for the oracle",
            )
        self.pending.append(message)

    def on_status(self, received: Received[OracleStatus]) -> None:
        self.barrier.status(received.message.seq, received.message.model_version)

    def on_model(self, received: Received[ModelAnnouncement], _origin: Origin) -> None:
        announcement = received.message
        try:
            switch = self.take(announcement)
        except InputRejectedError as rejected:
            self._acks.model_rejected(announcement, rejected)
            raise
        if switch is None:
            return  # our own version, or an older one answered by a lagging queryable
        model, recalibrated = switch.model, switch.recalibration
        self.events.event(
            "model_adopted",
            "info",
            f"model version {model.version} in force from the next tick "
            f"({model.document.oracle_updates} oracle update(s))"
            + ("; a recalibration: filters start afresh" if recalibrated else ""),
            model_version=model.version,
            oracle_updates=model.document.oracle_updates,
            tick=announcement.tick,
            recalibration=recalibrated,
            armband_shift=model.alignment_shift,
            fingerprint=model_fingerprint(model),
        )
        self._acks.model_adopted(model)

    def switched(self, switch: ModelSwitch) -> None:
        """Adopt a newer model of the same lineage, or restart with a recalibration: a new
        ensemble on a new standardisation shares no filter history with the old one."""
        model = switch.model
        self.alignment = model.alignment
        self.algorithm = effective_algorithm(model, self.config)
        if switch.recalibration:
            self.state = InferenceState(model.ensemble, self.algorithm)
        else:
            self.state.adopt(model.ensemble)

    def on_config(self, received: Received[DeviceConfig]) -> None:
        config = received.message
        try:
            newer = is_newer_config(config, self.config_version)
        except InputRejectedError as rejected:
            self._acks.config_rejected(config, rejected)
            raise
        if not newer:
            self._acks.config_applied(config)  # its deployer waits, if a query reply came first
            return  # the same config again (a query reply and a put of it, say)
        self.config = config
        self.algorithm = effective_algorithm(self.model, config)
        self.events.event(
            "config_applied",
            "info",
            f"config version {config.config_version} in force from the next tick",
            config_version=config.config_version,
            thresholds=config.thresholds.model_dump(),
            oracle=config.oracle.model_dump(),
        )
        self._acks.config_applied(config)

    # --- ticks --------------------------------------------------------------------------------

    def advance(self, now_ns: int) -> None:
        """Process every pending tick the oracle barrier lets through, in order."""
        while self.pending:
            verdict = self.barrier.check(now_ns, self.model.version)
            self._report(verdict)
            if not verdict.proceed:
                return
            self._step(self.pending.popleft())

    def deadline_ns(self) -> int | None:
        return self.barrier.deadline_ns() if self.pending else None

    def _step(self, message: FeatureVector) -> None:
        features = np.asarray(message.features, dtype=np.float64)
        seen = message.features
        if self.alignment is not None and self.model.alignment_shift:
            features = shift_emg(self.alignment, features, self.model.alignment_shift)
            seen = features.tolist()
        output = self.state.step(features, self.algorithm)
        common: dict[str, Any] = {
            "device": self.device,
            "seq": message.seq,
            "sensor_time_ns": message.sensor_time_ns,
            "model_version": self.model.version,
            "config_version": self.config_version,
        }
        # Learner outputs first: the oracle starts on them while the intent travels on.
        self._learners.put(
            LearnerOutputs(
                **common,
                features=seen,  # as the ensemble saw them (turned, for aligned-dssm)
                filtered_probabilities=output.filtered.tolist(),
                entropies=output.entropies.tolist(),
            )
        )
        self._intents.put(
            IntentMessage(
                **common,
                intent=output.intent,
                ensemble_probabilities=output.ensemble.tolist(),
                oracle_updates=self.model.document.oracle_updates,
            )
        )
        self.barrier.processed(message.seq)

    def _report(self, verdict: Verdict) -> None:
        if verdict.fetch_model:
            # The oracle named a model version that never arrived: ask for it.
            self.follower.query(attempts=3)
        for notice in verdict.events:
            self.events.publish(notice)


def barrier_for(model: Model, *, oracle_wait_ms: float, lockstep: bool) -> OracleBarrier:
    """The barrier of a device running ``model``: off for static models."""
    return OracleBarrier(
        enabled=model.document.algorithm.adapt,
        wait_ns=None if lockstep else math.ceil(oracle_wait_ms * 1e6),
        warn_after_ns=1_000_000_000,
    )
