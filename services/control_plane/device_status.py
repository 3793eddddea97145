"""What the control plane knows about each device from the bus: presence, the latest intent,
motor command, model and error, and message rates over a sliding window.
Updated from the link's threads, read from request threads; one lock guards it all."""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import cast

from orthosis.intents import Intent, MotorCommand
from orthosis.wire.messages import (
    AcknowledgedConfig,
    Acknowledgement,
    Event,
    IntentMessage,
    MotorCommandMessage,
)
from orthosis_services.control_plane.api_models import (
    DeviceStatus,
    IntentName,
    MotorCommandName,
    Watchdog,
)

# Every source of ``MotorCommandMessage`` (a unit test checks): a missing one was an HTTP 500
# of every status read while a calibration drove the motor.
_WATCHDOG_OF_SOURCE: dict[str, Watchdog] = {
    "classifier": "ok",
    "watchdog": "holding",
    "override": "override",
    "calibration": "calibration",
}


def intent_name(intent: Intent) -> IntentName:
    return cast(IntentName, intent.name.lower())


def motor_command_name(command: MotorCommand) -> MotorCommandName:
    return cast(MotorCommandName, command.name.lower())


def watchdog_of(command: MotorCommandMessage | None) -> Watchdog:
    """What drives the motor, from the source of its latest command (``unknown`` for none,
    or for a source newer than this control plane: a status read never fails on it)."""
    return "unknown" if command is None else _WATCHDOG_OF_SOURCE.get(command.source, "unknown")


@dataclass
class _Device:
    services: set[str] = field(default_factory=set)
    intent: IntentMessage | None = None
    motor_command: MotorCommandMessage | None = None
    model_version: int | None = None
    oracle_updates: int | None = None
    applied_version: int | None = None
    last_error: str | None = None
    arrivals: dict[str, deque[int]] = field(default_factory=dict)


class DeviceStatusBoard:
    """Per-device state; every method is thread-safe."""

    def __init__(
        self, rate_window_s: float, *, clock_ns: Callable[[], int] = time.monotonic_ns
    ) -> None:
        self._window_ns = round(rate_window_s * 1e9)
        self._clock_ns = clock_ns
        self._lock = threading.Lock()
        self._devices: dict[str, _Device] = {}

    def _device(self, device: str) -> _Device:
        return self._devices.setdefault(device, _Device())

    def seen(self) -> list[str]:
        with self._lock:
            return sorted(self._devices)

    def services(self, device: str) -> set[str]:
        """The services holding a liveliness token for ``device`` (empty if never seen)."""
        with self._lock:
            state = self._devices.get(device)
            return set() if state is None else set(state.services)

    def presence(self, device: str, service: str, *, alive: bool) -> None:
        with self._lock:
            services = self._device(device).services
            if alive:
                services.add(service)
            else:
                services.discard(service)

    def arrived(self, device: str, topic: str) -> None:
        now = self._clock_ns()
        with self._lock:
            arrivals = self._device(device).arrivals.setdefault(topic, deque())
            arrivals.append(now)
            while arrivals and arrivals[0] < now - self._window_ns:
                arrivals.popleft()

    def intent(self, message: IntentMessage) -> None:
        with self._lock:
            state = self._device(message.device)
            state.intent = message
            state.model_version = message.model_version
            state.oracle_updates = message.oracle_updates
            state.applied_version = message.config_version

    def motor_command(self, message: MotorCommandMessage) -> None:
        with self._lock:
            self._device(message.device).motor_command = message

    def event(self, event: Event) -> None:
        with self._lock:
            state = self._device(event.device)
            if event.severity != "info":
                state.last_error = f"{event.service}: {event.kind}: {event.text}"
            if event.service == "inference" and event.kind == "config_applied":
                version = event.details.get("config_version")
                if isinstance(version, int):
                    state.applied_version = version
            if event.service == "inference" and event.kind in ("model_adopted", "model_loaded"):
                version = event.details.get("model_version")
                if isinstance(version, int):
                    state.model_version = version

    def acknowledgement(self, acknowledgement: Acknowledgement) -> None:
        """Inference's applied config version, from its acknowledgement (which, unlike the
        event, is never dropped)."""
        subject = acknowledgement.subject
        if (
            acknowledgement.service == "inference"
            and acknowledgement.outcome == "applied"
            and isinstance(subject, AcknowledgedConfig)
        ):
            with self._lock:
                self._device(acknowledgement.device).applied_version = subject.config_version

    def model(self, device: str, model_version: int, oracle_updates: int) -> None:
        with self._lock:
            state = self._device(device)
            if state.model_version is None or model_version > state.model_version:
                state.model_version = model_version
                state.oracle_updates = oracle_updates

    def applied_version(self, device: str) -> int | None:
        with self._lock:
            state = self._devices.get(device)
            return None if state is None else state.applied_version

    def latest_motor_command(self, device: str) -> MotorCommandName | None:
        with self._lock:
            state = self._devices.get(device)
            if state is None or state.motor_command is None:
                return None
            return motor_command_name(state.motor_command.command)

    def status(self, device: str, config_version: int) -> DeviceStatus:
        now = self._clock_ns()
        with self._lock:
            state = self._devices.get(device, _Device())
            rates = {
                topic: sum(1 for t in arrivals if t >= now - self._window_ns)
                / (self._window_ns / 1e9)
                for topic, arrivals in sorted(state.arrivals.items())
            }
            command = state.motor_command
            return DeviceStatus(
                device=device,
                online=bool(state.services),
                services=sorted(state.services),
                model_version=state.model_version,
                oracle_updates=state.oracle_updates,
                intent=None if state.intent is None else intent_name(state.intent.intent),
                motor_command=None if command is None else motor_command_name(command.command),
                config_version=config_version,
                applied_version=state.applied_version,
                rates_hz=rates,
                last_error=state.last_error,
                watchdog=watchdog_of(command),
            )
