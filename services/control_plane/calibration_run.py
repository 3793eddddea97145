"""One calibration of one device, run in its own worker thread: it gives each cue of the
protocol on the bus (``keys.cue``) with its label (``keys.label``), drives the motor as the
protocol says (``keys.calibration_motor``, repeated as the motor bridge's heartbeat), records
the device's sensors, and at the end trains the initial ensemble and standardisation exactly
as ``orthosis train`` does, stores the model as a snapshot and deploys it, and keeps the
thresholds suggested from the same recording (``algorithm.threshold_suggestion``) for the
therapist to apply or not."""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from enum import StrEnum

import zenoh

from orthosis.algorithm.algorithm_config import AlgorithmConfig
from orthosis.algorithm.methods import train
from orthosis.algorithm.threshold_suggestion import ThresholdSuggestion, suggest_thresholds
from orthosis.errors import OrthosisError
from orthosis.intents import Intent, MotorCommand
from orthosis.model.model_file import Method, Model
from orthosis.protocols import ProtocolStep, ScriptedSession
from orthosis.recording import Recording
from orthosis.wire import keys
from orthosis.wire.keys import Modality
from orthosis.wire.messages import (
    Cue,
    EmgSample,
    JointAngleSample,
    LabelSample,
    MotorPositionSample,
    PressureSample,
)
from orthosis_services.bus import (
    BatchSink,
    Delivery,
    EventPublisher,
    Inbox,
    RejectionReporter,
    StreamPublisher,
    TypedPublisher,
)
from orthosis_services.control_plane.auth import Principal
from orthosis_services.control_plane.calibration_capture import CueMark, SensorCapture
from orthosis_services.control_plane.calibration_motor import MotorHeartbeat
from orthosis_services.control_plane.errors import ControlPlaneError

logger = logging.getLogger(__name__)

SERVICE = "control_plane"
POLL_S = 0.02  # how often the worker looks for a cancel between cues
FIRST_SAMPLE_TIMEOUT_S = 5.0


class CalibrationState(StrEnum):
    IDLE = "idle"
    RUNNING = "running"
    TRAINING = "training"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"


ACTIVE_STATES = (CalibrationState.RUNNING, CalibrationState.TRAINING)


@dataclass(frozen=True)
class CalibrationStatus:
    """Where a calibration is. ``step`` counts cues given (0 before the first); ``cue_*``
    describe the cue in force; ``cue_started_ns`` is wall-clock time (``time.time_ns``)."""

    state: CalibrationState
    calibration_id: str | None = None
    protocol: str | None = None
    started_by: str | None = None
    step: int = 0
    steps: int = 0
    cue: str | None = None
    instruction: Intent | None = None
    motor_command: MotorCommand | None = None
    cue_started_ns: int | None = None
    cue_duration_ns: int | None = None
    progress: float = 0.0
    snapshot_id: int | None = None
    model_version: int | None = None
    error: str | None = None


@dataclass(frozen=True)
class TrainingChoice:
    """What the end of a calibration trains, as ``orthosis train --method --seed`` would."""

    method: Method = "dssm-partial"
    seed: int = 0


class CalibrationCancelledError(ControlPlaneError):
    """Raised inside the worker when a cancel arrives; never leaves it."""


class CalibrationFailedError(ControlPlaneError):
    """The calibration cannot go on (no sensor data); the text says why."""


DeployFunction = Callable[[str, Model, str, str, Principal], tuple[int, int]]
AuditFunction = Callable[[Principal, str, str, object, object], None]
KeepSuggestionFunction = Callable[[str, str, int, ThresholdSuggestion], object]


class CalibrationRun:
    """One calibration; ``start`` spawns the worker, ``cancel`` asks it to stop cleanly."""

    def __init__(
        self,
        session: zenoh.Session,
        device: str,
        protocol: ScriptedSession,
        who: Principal,
        *,
        deploy: DeployFunction,
        audit: AuditFunction,
        keep_suggestion: KeepSuggestionFunction,
        training: TrainingChoice,
        motor_seq_start: int,
    ) -> None:
        self.device = device
        self.protocol = protocol
        self.who = who
        self.calibration_id = uuid.uuid4().hex[:16]
        self._session = session
        self._deploy = deploy
        self._audit = audit
        self._keep_suggestion = keep_suggestion
        self._training = training
        self._cancel = threading.Event()
        self._lock = threading.Lock()
        self._deploying = False
        self._motor_seq = motor_seq_start
        self._status = CalibrationStatus(
            CalibrationState.RUNNING,
            calibration_id=self.calibration_id,
            protocol=protocol.name,
            started_by=who.name,
            steps=len(protocol.steps),
        )
        self._started_ns = 0
        self._thread = threading.Thread(
            target=self._work, name=f"calibration {device}", daemon=True
        )

    @property
    def motor_seq(self) -> int:
        """The next calibration motor seq (numbering continues across calibrations)."""
        return self._motor_seq

    def start(self) -> None:
        self._thread.start()

    def join(self, timeout_s: float) -> bool:
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def status(self) -> CalibrationStatus:
        with self._lock:
            status = self._status
        if status.state == CalibrationState.RUNNING and self._started_ns:
            elapsed = time.monotonic_ns() - self._started_ns
            status = replace(status, progress=min(elapsed / self.protocol.duration_ns, 1.0))
        return status

    def cancel(self) -> bool:
        """Ask the worker to stop; False when it is already deploying (too late to cancel)."""
        with self._lock:
            if self._deploying:
                return False
            self._cancel.set()
            return True

    def _set(self, **changes: object) -> None:
        with self._lock:
            self._status = replace(self._status, **changes)  # type: ignore[arg-type]

    # --- the worker ---------------------------------------------------------------------------

    def _work(self) -> None:
        device, who = self.device, self.who
        try:
            capture = self._perform()
            self._set(state=CalibrationState.TRAINING, progress=1.0, cue=None, instruction=None)
            model = train(
                self._training.method,
                capture,
                seed=self._training.seed,
                algorithm=AlgorithmConfig(),
            )
            suggestion, suggestion_note = self._suggest(capture)
            with self._lock:
                if self._cancel.is_set():
                    raise CalibrationCancelledError("cancelled before deployment")
                self._deploying = True
            stamp = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
            note = (
                f"{self.protocol.name} protocol by {who.name}: {self._training.method}, seed "
                f"{self._training.seed}, {capture.n_ticks} labelled ticks"
            )
            snapshot_id, version = self._deploy(device, model, f"calibration {stamp}", note, who)
            if suggestion is not None:
                self._keep_suggestion(device, self.calibration_id, snapshot_id, suggestion)
        except CalibrationCancelledError:
            logger.info("%s: calibration %s cancelled", device, self.calibration_id)
            self._set(state=CalibrationState.CANCELLED, cue=None, instruction=None)
            self._audit_quietly("calibration_cancelled", {"step": self._status.step})
            return
        except (ControlPlaneError, OrthosisError, OSError, ValueError, TimeoutError) as error:
            logger.warning("%s: calibration %s failed: %s", device, self.calibration_id, error)
            self._set(state=CalibrationState.FAILED, error=str(error), cue=None, instruction=None)
            self._audit_quietly("calibration_failed", {"error": str(error)})
            return
        except Exception as error:  # the worker must report, whatever broke
            logger.exception("%s: calibration %s broke", device, self.calibration_id)
            self._set(state=CalibrationState.FAILED, error=f"internal error: {error}")
            self._audit_quietly("calibration_failed", {"error": f"internal error: {error}"})
            return
        self._set(state=CalibrationState.DONE, snapshot_id=snapshot_id, model_version=version)
        self._audit_quietly(
            "calibration_deployed",
            {"snapshot_id": snapshot_id, "model_version": version, "ticks": capture.n_ticks,
             "threshold_suggestion": suggestion_note},
        )  # fmt: skip

    def _suggest(self, capture: Recording) -> tuple[ThresholdSuggestion | None, object]:
        """The suggestion from the calibration, and what the audit says of it. A recording
        too short to cross-validate still deploys its model: the suggestion is advice."""
        try:
            suggestion = suggest_thresholds(
                self._training.method, capture, seed=self._training.seed
            )
        except OrthosisError as error:
            logger.warning("%s: no threshold suggestion: %s", self.device, error)
            return None, {"error": str(error)}
        return suggestion, suggestion.thresholds.model_dump()

    def _audit_quietly(self, action: str, after: dict[str, object]) -> None:
        try:
            self._audit(self.who, self.device, action, {"calibration_id": self.calibration_id},
                        {"calibration_id": self.calibration_id, **after})  # fmt: skip
        except Exception:  # the audit store failing must not hide the calibration's outcome
            logger.exception("%s: could not audit %s", self.device, action)

    def _perform(self) -> Recording:
        """Give the protocol's cues and record; the labelled recording at the end."""
        session, device = self._session, self.device
        reporter = RejectionReporter(SERVICE, EventPublisher(session))
        capture = SensorCapture()
        cues = TypedPublisher(session, keys.cue(device), Cue, Delivery.STATE)
        batches = BatchSink(session, f"{SERVICE}-calibration")
        labels = StreamPublisher(session, batches, keys.label(device), LabelSample)
        motor = MotorHeartbeat(session, device, self.calibration_id, seq_start=self._motor_seq)
        finished = False
        try:
            with Inbox(session, reporter) as inbox:
                inbox.subscribe(keys.sensor(device, Modality.EMG), EmgSample, capture.on_emg)
                inbox.subscribe(
                    keys.sensor(device, Modality.MOTOR), MotorPositionSample, capture.on_motor
                )
                inbox.subscribe(
                    keys.sensor(device, Modality.IMU), JointAngleSample, capture.on_joint_angle
                )
                inbox.subscribe(
                    keys.sensor(device, Modality.PRESSURE), PressureSample, capture.on_pressure
                )
                self._await_first_sample(inbox, capture)
                motor.start()
                marks = self._give_cues(inbox, reporter, capture, cues, labels, motor)
                finished = True
        finally:
            # Finished, cancelled or failed: the subject relaxes, the bridge holds the motor.
            text = "Calibration finished: relax" if finished else "Calibration stopped: relax"
            try:
                motor.stop()
                self._motor_seq = motor.next_seq
                cues.put(self._cue_message(None, capture.sensor_time_now_ns(), text))
            finally:
                reporter.flush()
                cues.close()
                labels.close()
                batches.close()
        name = f"calibration-{device}-{self.calibration_id}"
        return capture.recording(name, marks)

    def _await_first_sample(self, inbox: Inbox, capture: SensorCapture) -> None:
        deadline = time.monotonic() + FIRST_SAMPLE_TIMEOUT_S
        while not capture.first_emg.is_set():
            if self._cancel.is_set():
                raise CalibrationCancelledError("cancelled before the first cue")
            if time.monotonic() > deadline:
                raise CalibrationFailedError(
                    f"no EMG from device {self.device} within {FIRST_SAMPLE_TIMEOUT_S:g} s: "
                    "is its gateway streaming?"
                )
            inbox.dispatch(POLL_S)

    def _give_cues(
        self,
        inbox: Inbox,
        reporter: RejectionReporter,
        capture: SensorCapture,
        cues: TypedPublisher[Cue],
        labels: StreamPublisher[LabelSample],
        motor: MotorHeartbeat,
    ) -> list[CueMark]:
        """Cues and motor commands on time (from the first cue), recording meanwhile."""
        steps = self.protocol.steps
        motor_events = self.protocol.motor_events()
        marks: list[CueMark] = []
        next_cue = next_motor = 0
        self._started_ns = started_ns = time.monotonic_ns()
        while True:
            elapsed_ns = time.monotonic_ns() - started_ns
            while next_cue < len(steps) and steps[next_cue].start_ns <= elapsed_ns:
                marks.append(self._give_cue(next_cue, capture, cues, labels))
                next_cue += 1
            while next_motor < len(motor_events) and motor_events[next_motor][0] <= elapsed_ns:
                command = motor_events[next_motor][1]
                motor.command(command)
                self._set(motor_command=command)
                next_motor += 1
            if elapsed_ns >= self.protocol.duration_ns:
                return marks
            if self._cancel.is_set():
                raise CalibrationCancelledError(f"cancelled at step {next_cue}")
            due_ns = [self.protocol.duration_ns, elapsed_ns + round(POLL_S * 1e9)]
            if next_cue < len(steps):
                due_ns.append(steps[next_cue].start_ns)
            if next_motor < len(motor_events):
                due_ns.append(motor_events[next_motor][0])
            inbox.dispatch(max(min(due_ns) - elapsed_ns, 0) / 1e9)
            reporter.flush()

    def _give_cue(
        self,
        index: int,
        capture: SensorCapture,
        cues: TypedPublisher[Cue],
        labels: StreamPublisher[LabelSample],
    ) -> CueMark:
        step = self.protocol.steps[index]
        sensor_ns = capture.sensor_time_now_ns()
        cues.put(self._cue_message(index, sensor_ns, step.cue))
        labels.put(
            LabelSample(device=self.device, seq=index, sensor_time_ns=sensor_ns, intent=step.label)
        )
        labels.sink.flush()  # one label per cue: its batch goes now
        self._set(
            step=index + 1,
            cue=step.cue,
            instruction=step.instruction,
            cue_started_ns=time.time_ns(),
            cue_duration_ns=step.duration_ns,
        )
        return CueMark(sensor_ns, step.duration_ns, step.label)

    def _cue_message(self, index: int | None, sensor_ns: int, text: str) -> Cue:
        """The cue of step ``index``, or (None) the final one: relax."""
        steps = self.protocol.steps
        step: ProtocolStep | None = None if index is None else steps[index]
        relax = Intent.RELAX
        return Cue(
            device=self.device,
            calibration_id=self.calibration_id,
            seq=len(steps) if index is None else index,
            protocol=self.protocol.name,
            step=len(steps) if index is None else index,
            steps=len(steps),
            condition=int(steps[-1].condition if step is None else step.condition),
            text=text,
            instruction=relax if step is None else step.instruction,
            label=relax if step is None else step.label,
            duration_ns=0 if step is None else step.duration_ns,
            motor_command=None if step is None else step.motor_command,
            motor_delay_ns=None if step is None else step.motor_delay_ns,
            sensor_time_ns=sensor_ns,
            wall_time_ns=time.time_ns(),
            final=step is None,
        )
