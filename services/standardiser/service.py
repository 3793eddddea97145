"""The standardiser: per device it subscribes to the sensor topics its model needs and to
``keys.model``, runs ``DeviceFeatures`` in the thread calling ``serve`` and publishes each
completed tick as a ``FeatureVector``; bad input is rejected, counted and reported."""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from orthosis.errors import ModelFormatError
from orthosis.model.model_file import Model, model_from_dict
from orthosis.wire import keys
from orthosis.wire.keys import Modality
from orthosis.wire.messages import (
    EmgSample,
    Event,
    FeatureVector,
    JointAngleSample,
    ModelAnnouncement,
    MotorPositionSample,
    PressureSample,
    SensorMessage,
)
from orthosis_services.bus import (
    Delivery,
    EventPublisher,
    Inbox,
    InputRejectedError,
    Precedence,
    Presence,
    Received,
    RejectionReporter,
    SequenceGuard,
    SequenceViolation,
    TypedPublisher,
    query_into,
)
from orthosis_services.standardiser.device_features import DeviceFeatures, Outcome
from orthosis_services.standardiser.settings import StandardiserSettings

logger = logging.getLogger(__name__)

SERVICE = "standardiser"

SCHEMAS: dict[Modality, type[SensorMessage]] = {
    Modality.EMG: EmgSample,
    Modality.IMU: JointAngleSample,
    Modality.PRESSURE: PressureSample,
    Modality.MOTOR: MotorPositionSample,
}


class _SequenceOnly(SequenceGuard):
    """Checks seq only: sensor time is ``DeviceFeatures``' business, because the guard
    advances on a sample that a later check rejects — one sample far in the future would
    then get every good sample after it refused as going backwards."""

    def check(
        self, stream: str, seq: int, sensor_time_ns: int | None, received_ns: int
    ) -> SequenceViolation | None:
        return super().check(stream, seq, None, received_ns)


class DeviceChannel:
    """One device's ``DeviceFeatures`` wired to its publisher and the reporters."""

    def __init__(
        self,
        session: zenoh.Session,
        features: DeviceFeatures,
        reporter: RejectionReporter,
        publish_event: Callable[[Event], None],
    ) -> None:
        self.features = features
        self.device = features.device
        self._reporter = reporter
        self._publish_event = publish_event
        self._publisher = TypedPublisher(
            session, keys.features(self.device), FeatureVector, Delivery.DATA_STREAM
        )

    def close(self) -> None:
        self._publisher.close()

    def handler(self, modality: Modality) -> Callable[[Received[Any]], None]:
        def on_sample(received: Received[Any]) -> None:
            self._apply(self.features.sample(modality, received.message, received.received_ns))

        return on_sample

    def on_model(self, received: Received[ModelAnnouncement]) -> None:
        try:
            model = model_from_dict(received.message.model)
        except ModelFormatError as error:
            raise InputRejectedError("invalid_model", str(error)) from None
        current = self.features.model
        if model.version == current.version and model.document == current.document:
            return  # the same model again (a start-up query reply and the file, say)
        notice = self.features.adopt(model)
        self._apply(Outcome(notices=[notice]))

    def _apply(self, outcome: Outcome) -> None:
        for vector in outcome.features:
            self._publisher.put(vector)
        for rejection in outcome.rejections:
            self._reporter.reject(
                self.device, rejection.topic, rejection.reason, rejection.text,
                sensor_time_ns=rejection.sensor_time_ns,
            )  # fmt: skip
        for notice in outcome.notices:
            log = logger.info if notice.severity == "info" else logger.warning
            log("%s: %s: %s", self.device, notice.kind, notice.text)
            self._publish_event(
                Event(
                    device=self.device, service=SERVICE, kind=notice.kind,
                    severity=notice.severity, text=notice.text, wall_time_ns=time.time_ns(),
                    details=notice.details,
                )
            )  # fmt: skip


class Standardiser:
    """The service. Receives an open session and the model loaded from ``--model``."""

    def __init__(
        self, session: zenoh.Session, settings: StandardiserSettings, model: Model
    ) -> None:
        self._session = session
        self._settings = settings
        self._model = model

    def _device_features(self, device: str) -> DeviceFeatures:
        settings = self._settings
        return DeviceFeatures(
            device,
            self._model,
            emg_kind=settings.emg_kind,
            envelope_window_samples=settings.envelope_window_samples,
            max_time_jump_ns=round(settings.max_time_jump_s * 1e9),
            lateness_ns=round(settings.alignment_lateness_ms * 1e6),
            resync_after_ns=round(settings.resync_after_s * 1e9),
        )

    def serve(self, stop: threading.Event) -> None:
        settings = self._settings
        publish_event = EventPublisher(self._session)
        reporter = RejectionReporter(
            SERVICE, publish_event, min_interval_s=settings.event_interval_s
        )
        with contextlib.ExitStack() as stack:
            inbox = stack.enter_context(
                Inbox(
                    self._session,
                    reporter,
                    sequence=_SequenceOnly(resync_after_s=settings.resync_after_s),
                )
            )
            queries: list[threading.Thread] = []
            for device in settings.devices:
                channel = DeviceChannel(
                    self._session, self._device_features(device), reporter, publish_event
                )
                stack.callback(channel.close)
                models = inbox.subscribe(
                    keys.model(device), ModelAnnouncement, channel.on_model,
                    precedence=Precedence.URGENT,
                )  # fmt: skip
                for modality in channel.features.modalities:
                    inbox.subscribe(
                        keys.sensor(device, modality), SCHEMAS[modality], channel.handler(modality)
                    )
                if settings.query_model:
                    # In the background: a restarted standardiser adopts the model the system
                    # runs now; the replies are validated by the inbox like any announcement.
                    thread = threading.Thread(
                        target=query_into,
                        args=(self._session, keys.model(device), models),
                        kwargs={"stop": stop},
                        name=f"model query {device}",
                        daemon=True,
                    )
                    thread.start()
                    queries.append(thread)
            stack.enter_context(Presence(self._session, SERVICE, settings.devices))
            logger.info("%s ready for devices %s", SERVICE, ", ".join(settings.devices))
            while not stop.is_set():
                inbox.dispatch(0.05)
                reporter.flush()
            for thread in queries:
                thread.join()
