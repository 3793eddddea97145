"""Calibration of a device from the control plane: which protocols it offers, what it needs
from the rest of the service (``CalibrationDeps``), and ``Calibrations``, which starts,
reports and cancels one calibration per device (each run in ``calibration_run``)."""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import zenoh

from orthosis.algorithm.threshold_suggestion import ThresholdSuggestion
from orthosis.errors import InvalidInputError
from orthosis.model.model_file import Model
from orthosis.protocols import ProtocolTiming, ScriptedSession, abbreviated_protocol
from orthosis_services.control_plane.auth import Principal
from orthosis_services.control_plane.calibration_run import (
    ACTIVE_STATES,
    CalibrationRun,
    CalibrationState,
    CalibrationStatus,
    TrainingChoice,
)
from orthosis_services.control_plane.errors import ControlPlaneError, UnknownDeviceError

# The services a calibration needs: the sensors, and the motor the protocol moves.
REQUIRED_SERVICES = ("gateway", "motor_bridge")


def practice_protocol() -> ScriptedSession:
    """One short cycle of the abbreviated protocol (about 12 s): to rehearse the cues with a
    subject, and for tests. Holds still outlast the motor's travel."""
    timing = ProtocolTiming(
        settle_s=(1.5, 1.5), hold_s=(3.0, 3.0), relax_s=(2.0, 2.0), cycles=(1, 1),
        motor_delay_s=(0.8, 0.8),
    )  # fmt: skip
    session = abbreviated_protocol(timing=timing)
    return ScriptedSession("practice", session.steps)


# Name → the script, fixed timing (the middle of the paper's ranges: the same every time).
PROTOCOLS: Mapping[str, Callable[[], ScriptedSession]] = MappingProxyType(
    {"abbreviated": abbreviated_protocol, "practice": practice_protocol}
)


@dataclass(frozen=True)
class CalibrationDeps:
    """What calibration needs from the control plane (``app.create_app`` builds it)."""

    session: zenoh.Session
    # save a trained model as a snapshot and deploy it; returns (snapshot_id, model_version)
    save_and_deploy: Callable[[str, Model, str, str, Principal], tuple[int, int]]
    #                    device, model, name, note, who
    audit: Callable[[Principal, str, str, object, object], None]
    #                who, device, action, before, after
    # the services holding a liveliness token for a device, as the control plane's one
    # presence watch has seen them (the same the devices endpoint reports)
    present: Callable[[str], set[str]]
    # keep the thresholds a calibration suggests, with the snapshot of the model it trained
    keep_suggestion: Callable[[str, str, int, ThresholdSuggestion], object]
    #                         device, calibration_id, snapshot_id, suggestion
    protocols: Mapping[str, Callable[[], ScriptedSession]] = field(
        default_factory=lambda: PROTOCOLS
    )
    training: TrainingChoice = field(default_factory=TrainingChoice)


class CalibrationConflictError(ControlPlaneError):
    """The request does not fit the device's state (already running, nothing to cancel,
    a needed service absent); the text says which."""


class Calibrations:
    """One calibration at a time per device; every device's last one is kept for status."""

    def __init__(self, deps: CalibrationDeps) -> None:
        self._deps = deps
        self._runs: dict[str, CalibrationRun] = {}
        self._motor_seq: dict[str, int] = {}
        self._lock = threading.Lock()
        self._closed = False

    @property
    def protocol_names(self) -> tuple[str, ...]:
        return tuple(self._deps.protocols)

    def start(self, device: str, protocol: str, who: Principal) -> CalibrationStatus:
        """Start ``protocol`` for ``device``: ``UnknownDeviceError`` (404) when no service
        serves it, ``CalibrationConflictError`` (409) when one runs already or the gateway or
        motor bridge is absent, ``InvalidInputError`` (422) for an unknown protocol."""
        factory = self._deps.protocols.get(protocol)
        if factory is None:
            raise InvalidInputError(
                f"protocol {protocol!r} is unknown; choose from {', '.join(self._deps.protocols)}"
            )
        self._check_services(device)
        with self._lock:
            if self._closed:
                raise CalibrationConflictError("the control plane is stopping")
            running = self._runs.get(device)
            if running is not None and running.status().state in ACTIVE_STATES:
                raise CalibrationConflictError(
                    f"a calibration ({running.protocol.name}, by {running.who.name}) is already "
                    f"running for device {device}; cancel it first"
                )
            run = CalibrationRun(
                self._deps.session, device, factory(), who,
                deploy=self._deps.save_and_deploy, audit=self._deps.audit,
                keep_suggestion=self._deps.keep_suggestion, training=self._deps.training,
                motor_seq_start=running.motor_seq if running is not None else 0,
            )  # fmt: skip
            # Audited before it is kept and started, all under the lock: a failing audit
            # leaves no run that never started (it would block the device as "running"), and
            # ``close`` only ever sees started runs.
            self._deps.audit(
                who, device, "calibration_started", None,
                {"calibration_id": run.calibration_id, "protocol": protocol},
            )  # fmt: skip
            self._runs[device] = run
            run.start()
        return run.status()

    def status(self, device: str) -> CalibrationStatus:
        with self._lock:
            run = self._runs.get(device)
        if run is not None:
            return run.status()
        self._check_known(device)
        return CalibrationStatus(CalibrationState.IDLE)

    def cancel(self, device: str, who: Principal) -> CalibrationStatus:
        """Ask the running calibration to stop (motor held, nothing deployed); 409 when none
        runs or it is already deploying its model."""
        with self._lock:
            run = self._runs.get(device)
        if run is None:
            self._check_known(device)
        if run is None or run.status().state not in ACTIVE_STATES:
            raise CalibrationConflictError(f"no calibration is running for device {device}")
        if not run.cancel():
            raise CalibrationConflictError(
                f"the calibration of device {device} is deploying its model: too late to cancel"
            )
        run.join(timeout_s=5.0)  # it stops within a heartbeat, unless training
        return run.status()

    def close(self, timeout_s: float = 5.0) -> None:
        """Cancel every running calibration and wait for the workers (server shutdown); later
        starts are refused."""
        with self._lock:
            self._closed = True
            runs = list(self._runs.values())
        for run in runs:
            run.cancel()
        for run in runs:
            run.join(timeout_s)

    def _check_known(self, device: str) -> set[str]:
        present = self._deps.present(device)
        if not present:
            raise UnknownDeviceError(
                f"device {device[:80]!r} is unknown: no service serves it on the bus"
            )
        return present

    def _check_services(self, device: str) -> None:
        present = self._check_known(device)
        missing = [service for service in REQUIRED_SERVICES if service not in present]
        if missing:
            raise CalibrationConflictError(
                f"device {device} cannot be calibrated: no {' and no '.join(missing)} serves it "
                f"(present: {', '.join(sorted(present))})"
            )
