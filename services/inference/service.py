"""The inference service: one ``DeviceInference`` per device, all driven by one worker
thread. Per device it subscribes to features, oracle status, model announcements and config,
serves the current model on ``keys.model(device)``, and at start-up prefers a newer model
announced by the other services over its model file, so that a restarted service resumes."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence

import zenoh

from orthosis.kernels import step_kernels
from orthosis.model.model_file import Model
from orthosis_services.bus.device_runner import IDLE_WAKE_S, DeviceContext, serve_devices
from orthosis_services.inference.device_inference import SERVICE, DeviceInference, barrier_for
from orthosis_services.inference.settings import InferenceSettings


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

    def serve(self, stop: threading.Event) -> None:
        session, settings = self._session, self._settings
        step_kernels.warm_up()  # before the service says it is ready
        serve_devices(
            session, stop, SERVICE, settings, self._open_device,
            start=self._resume, wake_s=self._wake_s, step=self._advance,
        )  # fmt: skip

    def _open_device(self, context: DeviceContext, device: str) -> DeviceInference:
        settings, model = self._settings, self._models[device]
        barrier = barrier_for(
            model, oracle_wait_ms=settings.oracle_wait_ms, lockstep=settings.lockstep
        )
        return DeviceInference(context, device, model, barrier, query_config=settings.query_config)

    def _resume(self, _context: DeviceContext, devices: Sequence[DeviceInference]) -> None:
        for inference in devices:
            inference.resume(attempts=self._settings.model_query_attempts)

    def _wake_s(self, devices: Sequence[DeviceInference]) -> float:
        """Wake when the first oracle barrier may change its mind, at the latest after the
        idle interval."""
        deadlines = [d for d in (device.deadline_ns() for device in devices) if d is not None]
        if not deadlines:
            return IDLE_WAKE_S
        return min(IDLE_WAKE_S, max(min(deadlines) - self._clock_ns(), 0) / 1e9)

    def _advance(self, devices: Sequence[DeviceInference]) -> None:
        now_ns = self._clock_ns()
        for device in devices:
            device.advance(now_ns)
