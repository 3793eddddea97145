"""The inference service: one ``DeviceInference`` per device, all driven by one worker
thread. Per device it subscribes to features, oracle status, model announcements and config,
serves the current model on ``keys.model(device)``, and at start-up prefers a newer model
announced by the other services over its model file, so that a restarted service resumes."""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable

import zenoh

from orthosis.model.model_file import Model
from orthosis.wire import keys
from orthosis.wire.messages import (
    DeviceConfig,
    FeatureVector,
    ModelAnnouncement,
    OracleStatus,
)
from orthosis_services.bus import (
    EventPublisher,
    Inbox,
    Precedence,
    Presence,
    RejectionReporter,
    SequenceGuard,
    Subscription,
    query_into,
)
from orthosis_services.bus.model_source import newest_announced_model, start_model_query
from orthosis_services.inference.device_inference import SERVICE, DeviceInference, barrier_for
from orthosis_services.inference.settings import InferenceSettings

logger = logging.getLogger(__name__)

IDLE_WAKE_S = 0.05  # with nothing to wait for, wake this often to flush rejection reports


class InferenceService:
    """The service. Receives an open session and each device's model file contents;
    ``serve`` runs until ``stop`` is set."""

    def __init__(
        self,
        session: zenoh.Session,
        settings: InferenceSettings,
        models: dict[str, Model],
        *,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self._session = session
        self._settings = settings
        self._models = models
        self._clock_ns = clock_ns
        self._fetches: dict[str, threading.Thread] = {}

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
                    sequence=SequenceGuard(resync_after_s=settings.resync_after_s),
                )
            )
            devices: list[DeviceInference] = []
            model_subscriptions: dict[str, Subscription[ModelAnnouncement]] = {}
            config_queries: list[threading.Thread] = []
            for device in settings.devices:
                model = self._models[device]
                inference = DeviceInference(
                    self._session,
                    device,
                    model,
                    barrier_for(
                        model, oracle_wait_ms=settings.oracle_wait_ms, lockstep=settings.lockstep
                    ),
                    publish_event,
                )
                stack.callback(inference.close)
                devices.append(inference)
                model_subscriptions[device], configs = self._subscribe(inbox, inference)
                if settings.query_config:
                    config_queries.append(self._start_config_query(device, configs, stop))
            for inference in devices:
                # After subscribing: an update announced while the query runs is queued (and
                # ignored if not newer), not lost.
                self._resume(inference, stop)
            stack.enter_context(Presence(self._session, SERVICE, settings.devices))
            logger.info("%s ready for devices %s", SERVICE, ", ".join(settings.devices))
            self._loop(inbox, devices, model_subscriptions, reporter, stop)
            for thread in [*config_queries, *self._fetches.values()]:
                thread.join()

    def _resume(self, inference: DeviceInference, stop: threading.Event) -> None:
        """Prefer the newest compatible model another service announces over the file's."""
        newest = newest_announced_model(
            self._session,
            inference.device,
            inference.model,
            stop=stop,
            attempts=self._settings.model_query_attempts,
        )
        source = "the model file"
        if newest is not None:
            inference.switch_to(*newest)
            source = "the keys.model queryable"
        model = inference.model
        inference.event(
            "model_loaded",
            "info",
            f"running model version {model.version} from {source}",
            model_version=model.version,
            source="queryable" if newest is not None else "file",
            adapt=model.document.algorithm.adapt,
        )

    @staticmethod
    def _subscribe(
        inbox: Inbox, inference: DeviceInference
    ) -> tuple[Subscription[ModelAnnouncement], Subscription[DeviceConfig]]:
        device, urgent = inference.device, Precedence.URGENT
        # Model and config first when input queues up: they apply from the next tick on.
        models = inbox.subscribe(
            keys.model(device), ModelAnnouncement, inference.on_model, precedence=urgent
        )
        configs = inbox.subscribe(
            keys.config(device), DeviceConfig, inference.on_config, precedence=urgent
        )
        inbox.subscribe(
            keys.oracle_status(device), OracleStatus, inference.on_status, precedence=urgent
        )
        inbox.subscribe(keys.features(device), FeatureVector, inference.on_features)
        return models, configs

    def _start_config_query(
        self, device: str, configs: Subscription[DeviceConfig], stop: threading.Event
    ) -> threading.Thread:
        """Ask a config queryable (the control plane) for the current config, in the
        background; the reply is handled like a published config."""
        thread = threading.Thread(
            target=query_into,
            args=(self._session, keys.config(device), configs),
            kwargs={"stop": stop, "attempts": 3, "retry_interval_s": 0.2},
            name=f"config query {device}",
            daemon=True,
        )
        thread.start()
        return thread

    def _loop(
        self,
        inbox: Inbox,
        devices: list[DeviceInference],
        model_subscriptions: dict[str, Subscription[ModelAnnouncement]],
        reporter: RejectionReporter,
        stop: threading.Event,
    ) -> None:
        while not stop.is_set():
            deadlines = [d for d in (device.deadline_ns() for device in devices) if d is not None]
            timeout_s = IDLE_WAKE_S
            if deadlines:
                timeout_s = min(timeout_s, max(min(deadlines) - self._clock_ns(), 0) / 1e9)
            inbox.dispatch(timeout_s)
            now_ns = self._clock_ns()
            for device in devices:
                device.advance(now_ns)
                if device.wants_model:
                    device.wants_model = False
                    self._fetch_model(device.device, model_subscriptions[device.device], stop)
            reporter.flush()

    def _fetch_model(
        self, device: str, models: Subscription[ModelAnnouncement], stop: threading.Event
    ) -> None:
        """The oracle named a model version that never arrived: ask for it (one query at a
        time per device)."""
        running = self._fetches.get(device)
        if running is not None and running.is_alive():
            return
        self._fetches[device] = start_model_query(self._session, device, models, stop=stop)
