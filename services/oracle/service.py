"""The oracle / updater service: one ``DeviceOracle`` per device, driven by one worker thread.
Per device it subscribes to learner outputs, config and model announcements, serves the current
model on ``keys.model(device)``, and at start-up resumes from a newer model that inference
announces, so that a restarted oracle does not fall back to the model file's version."""

from __future__ import annotations

import threading
from collections.abc import Sequence

import zenoh

from orthosis.model.model_file import Model
from orthosis_services.bus.device_runner import DeviceContext, serve_devices
from orthosis_services.oracle.device_oracle import SERVICE, DeviceOracle
from orthosis_services.oracle.settings import OracleServiceSettings


class OracleService:
    """The service. Receives an open session and each device's model file contents;
    ``serve`` runs until ``stop`` is set."""

    def __init__(
        self, session: zenoh.Session, settings: OracleServiceSettings, models: dict[str, Model]
    ) -> None:
        self._session = session
        self._settings = settings
        self._models = models

    def serve(self, stop: threading.Event) -> None:
        serve_devices(
            self._session, stop, SERVICE, self._settings, self._open_device, start=self._resume
        )

    def _open_device(self, context: DeviceContext, device: str) -> DeviceOracle:
        return DeviceOracle(
            context, device, self._models[device], query_config=self._settings.query_config
        )

    def _resume(self, _context: DeviceContext, oracles: Sequence[DeviceOracle]) -> None:
        for oracle in oracles:
            oracle.resume(attempts=self._settings.model_query_attempts)
