"""The standardiser: per device it subscribes to the sensor topics its model needs and to
``keys.model``, runs ``DeviceFeatures`` in the thread calling ``serve`` and publishes each
completed tick as a ``FeatureVector``; bad input is rejected, counted and reported.

It follows the model inference runs, by the same rule (``orthosis.model.model_lineage``):
only a newer version, of the running lineage or a recalibration of it. It needs only the
feature names and the standardisation statistics, but statistics of a model that inference
refuses would standardise features for an ensemble nobody runs; and a model with other
feature names is refused as ``feature_mismatch``, the features being all it assembles.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import zenoh

from orthosis.model.model_file import Model
from orthosis.model.model_lineage import ModelSwitch, Rejected, decide
from orthosis.wire import keys
from orthosis.wire.keys import Modality
from orthosis.wire.messages import (
    EmgSample,
    FeatureVector,
    JointAngleSample,
    ModelAnnouncement,
    MotorPositionSample,
    PressureSample,
    SensorMessage,
)
from orthosis_services.bus import (
    InputRejectedError,
    Received,
    SequenceGuard,
    SequenceViolation,
)
from orthosis_services.bus.device_runner import DeviceContext, serve_devices
from orthosis_services.bus.model_follower import Origin
from orthosis_services.standardiser.device_features import DeviceFeatures, Outcome
from orthosis_services.standardiser.settings import StandardiserSettings

SERVICE = "standardiser"

SCHEMAS: dict[Modality, type[SensorMessage]] = {
    Modality.EMG: EmgSample,
    Modality.IMU: JointAngleSample,
    Modality.PRESSURE: PressureSample,
    Modality.MOTOR: MotorPositionSample,
}

# At start-up the model's services may come up after the standardiser: keep asking for ~5 s.
STARTUP_QUERY_ATTEMPTS, STARTUP_QUERY_RETRY_S = 10, 0.5


class _SequenceOnly(SequenceGuard):
    """Checks seq only: sensor time is ``DeviceFeatures``' business, because the guard
    advances on a sample that a later check rejects — one sample far in the future would
    then get every good sample after it refused as going backwards."""

    def check(
        self, stream: str, seq: int, sensor_time_ns: int | None, received_ns: int
    ) -> SequenceViolation | None:
        return super().check(stream, seq, None, received_ns)


class DeviceChannel:
    """One device's ``DeviceFeatures`` wired to its inputs, its publisher and the reporters."""

    def __init__(
        self, context: DeviceContext, features: DeviceFeatures, *, query_model: bool
    ) -> None:
        self.features = features
        self.device = features.device
        self._reporter = context.reporter
        self._events = context.events(self.device)
        self._publisher = context.stream_publisher(keys.features(self.device), FeatureVector)
        follower = context.follow_model(self.device, self.on_model)
        for modality in features.modalities:
            context.inbox.subscribe(
                keys.sensor(self.device, modality), SCHEMAS[modality], self.handler(modality)
            )
        if query_model:
            # In the background: a restarted standardiser adopts the newest model the system
            # runs now; the reply is judged in the worker thread like an announcement.
            follower.query(
                attempts=STARTUP_QUERY_ATTEMPTS, retry_interval_s=STARTUP_QUERY_RETRY_S, newest=1
            )

    def close(self) -> None:
        self._publisher.close()

    def handler(self, modality: Modality) -> Callable[[Received[Any]], None]:
        def on_sample(received: Received[Any]) -> None:
            self._apply(self.features.sample(modality, received.message, received.received_ns))

        return on_sample

    def on_model(self, received: Received[ModelAnnouncement], _origin: Origin) -> None:
        decision = decide(self.features.model, received.message)
        if isinstance(decision, Rejected):
            if decision.candidate is not None:
                self.features.check_features(decision.candidate)
            raise InputRejectedError(decision.reason.value, decision.text)
        if isinstance(decision, ModelSwitch):
            self._apply(Outcome(notices=[self.features.adopt(decision.model)]))

    def _apply(self, outcome: Outcome) -> None:
        for vector in outcome.features:
            self._publisher.put(vector)
        for rejection in outcome.rejections:
            self._reporter.reject(
                self.device, rejection.topic, rejection.reason, rejection.text,
                sensor_time_ns=rejection.sensor_time_ns,
            )  # fmt: skip
        for notice in outcome.notices:
            self._events.publish(notice)


class Standardiser:
    """The service. Receives an open session and the model loaded from ``--model``."""

    def __init__(
        self, session: zenoh.Session, settings: StandardiserSettings, model: Model
    ) -> None:
        self._session = session
        self._settings = settings
        self._model = model

    def serve(self, stop: threading.Event) -> None:
        sequence = _SequenceOnly(resync_after_s=self._settings.resync_after_s)
        serve_devices(
            self._session, stop, SERVICE, self._settings, self._open_device, sequence=sequence
        )

    def _open_device(self, context: DeviceContext, device: str) -> DeviceChannel:
        settings = self._settings
        features = DeviceFeatures(
            device,
            self._model,
            emg_kind=settings.emg_kind,
            envelope_window_samples=settings.envelope_window_samples,
            max_time_jump_ns=round(settings.max_time_jump_s * 1e9),
            lateness_ns=round(settings.alignment_lateness_ms * 1e6),
            resync_after_ns=round(settings.resync_after_s * 1e9),
        )
        return DeviceChannel(context, features, query_model=settings.query_model)
