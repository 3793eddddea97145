"""The oracle / updater service: one ``DeviceOracle`` per device, driven by one worker thread.
Per device it subscribes to learner outputs, config and model announcements, serves the current
model on ``keys.model(device)``, and at start-up resumes from a newer model that inference
announces, so that a restarted oracle does not fall back to the model file's version."""

from __future__ import annotations

import contextlib
import logging
import threading

import zenoh

from orthosis.model.model_file import Model
from orthosis.wire import keys
from orthosis.wire.messages import DeviceConfig, LearnerOutputs, ModelAnnouncement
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
from orthosis_services.oracle.device_oracle import SERVICE, DeviceOracle
from orthosis_services.oracle.settings import OracleServiceSettings

logger = logging.getLogger(__name__)

IDLE_WAKE_S = 0.05  # wake this often to flush rejection reports


class OracleService:
    """The service. Receives an open session and each device's model file contents;
    ``serve`` runs until ``stop`` is set."""

    def __init__(
        self, session: zenoh.Session, settings: OracleServiceSettings, models: dict[str, Model]
    ) -> None:
        self._session = session
        self._settings = settings
        self._models = models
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
            oracles: list[DeviceOracle] = []
            model_subscriptions: dict[str, Subscription[ModelAnnouncement]] = {}
            queries: list[threading.Thread] = []
            for device in settings.devices:
                oracle = DeviceOracle(self._session, device, self._models[device], publish_event)
                stack.callback(oracle.close)
                oracles.append(oracle)
                model_subscriptions[device], configs = self._subscribe(inbox, oracle)
                if settings.query_config:
                    queries.append(self._start_config_query(device, configs, stop))
            for oracle in oracles:
                # After subscribing, so that nothing published meanwhile is lost.
                self._resume(oracle, stop)
            stack.enter_context(Presence(self._session, SERVICE, settings.devices))
            logger.info("%s ready for devices %s", SERVICE, ", ".join(settings.devices))
            while not stop.is_set():
                inbox.dispatch(IDLE_WAKE_S)
                for oracle in oracles:
                    if oracle.wants_model:
                        oracle.wants_model = False
                        self._fetch_model(oracle.device, model_subscriptions[oracle.device], stop)
                reporter.flush()
            for thread in [*queries, *self._fetches.values()]:
                thread.join()

    def _resume(self, oracle: DeviceOracle, stop: threading.Event) -> None:
        """Prefer the newest compatible model another service announces over the file's."""
        newest = newest_announced_model(
            self._session,
            oracle.device,
            oracle.model,
            stop=stop,
            attempts=self._settings.model_query_attempts,
        )
        if newest is not None:
            oracle.switch_to(*newest)
        model = oracle.model
        source = "queryable" if newest is not None else "file"
        oracle.event(
            "model_loaded",
            "info",
            f"running model version {model.version} from the "
            f"{'keys.model queryable' if newest is not None else 'model file'}"
            + ("" if oracle.adapt else " (static: no updates)"),
            model_version=model.version,
            source=source,
            adapt=oracle.adapt,
        )

    @staticmethod
    def _subscribe(
        inbox: Inbox, oracle: DeviceOracle
    ) -> tuple[Subscription[ModelAnnouncement], Subscription[DeviceConfig]]:
        device, urgent = oracle.device, Precedence.URGENT
        models = inbox.subscribe(
            keys.model(device), ModelAnnouncement, oracle.on_model, precedence=urgent
        )
        configs = inbox.subscribe(
            keys.config(device), DeviceConfig, oracle.on_config, precedence=urgent
        )
        inbox.subscribe(keys.learners(device), LearnerOutputs, oracle.on_learners)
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

    def _fetch_model(
        self, device: str, models: Subscription[ModelAnnouncement], stop: threading.Event
    ) -> None:
        running = self._fetches.get(device)
        if running is not None and running.is_alive():
            return
        self._fetches[device] = start_model_query(self._session, device, models, stop=stop)
