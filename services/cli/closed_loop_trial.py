"""The paper's online functional task in closed loop against the simulated subject, in one
process, tick by tick: the subject's sensors → the live feature path (``FeatureAssembler``,
the model's standardisation) → the per-tick engine (``DeviceStream``: inference and
oracle) → the motor bridge's safety rule (``MotorSafety``) → a ``C`` frame down the serial
protocol → the firmware (``Firmware``: button, heartbeat, host command) → the subject's
motor (``SessionGenerator.drive_motor``), applied from the next 10 ms block.

Per method: calibrate on the subject's protocol recording (open loop, the experimenter moving
the motor, as the paper's calibration: the abbreviated protocol, the complete one for
se-full), train, then run ``orthosis.functional_task.pick_and_handover`` with every drift
effect of the subject on. Sensor time is the only clock, so a run is deterministic.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS, Thresholds
from orthosis.algorithm.methods import METHODS, train
from orthosis.algorithm.streaming import DeviceStream, TickOutput
from orthosis.features.feature_assembler import FeatureAssembler
from orthosis.features.feature_stage import FeatureSpec, FeatureTick
from orthosis.functional_task import FunctionalTask, TaskTiming, pick_and_handover
from orthosis.intents import MotorCommand
from orthosis.model.model_file import Method, Model
from orthosis.protocols import ProtocolStep
from orthosis.recording import Recording
from orthosis.sim.simulated_session import MotorDrive
from orthosis.sim.simulated_subject import (
    ProtocolScript,
    SessionGenerator,
    SimulatedStreams,
    SimulatedSubject,
    SimulatorEffects,
    streams_to_recording,
)
from orthosis.studies.trial_metrics import (
    HOLD,
    TendonRange,
    TrialScore,
    TrialTrace,
    score_trial,
)
from orthosis.wire.messages import IntentMessage, Override
from orthosis_services.device_emulator.firmware import Firmware
from orthosis_services.motor_bridge.behaviour import Behaviour
from orthosis_services.motor_bridge.motor_driver import MotorReading
from orthosis_services.motor_bridge.safety import MotorSafety
from orthosis_services.serial_link.frames import (
    MOTOR_EXTEND,
    MOTOR_HOLD,
    MOTOR_RETRACT,
    encode_frame,
)

DEVICE = "trial"
RECORDING = 0  # calibration and task share one wearing of the armband (its placement)
TASK_STREAM = 0x7A5C  # the task's timing: its own generator stream of the subject's seed
TICK_S = TICK_PERIOD_NS / 1e9
# What the firmware drives, in the trace's command codes.
_CODE_OF_DRIVE: dict[MotorDrive, int] = {
    "hold": HOLD,
    "extend": int(MotorCommand.EXTEND_TENDON),
    "retract": int(MotorCommand.RETRACT_TENDON),
}


class TrialConfig(BaseModel):
    """What to run: the subject (simulator seed), the ensemble seed, the task's length, the
    methods, optional thresholds and emergency-button presses ((start s, end s) of task
    time), and the simulator effects (all on: the subject drifts)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    subject_seed: int = Field(1, ge=0)
    seed: int = Field(0, ge=0)
    cycles: int = Field(12, ge=1, le=200)
    methods: tuple[Method, ...] = Field(METHODS, min_length=1)
    thresholds: Thresholds | None = None
    effects: SimulatorEffects = SimulatorEffects()
    button_presses: tuple[tuple[float, float], ...] = ()

    @model_validator(mode="after")
    def _presses_ordered(self) -> TrialConfig:
        for start, end in self.button_presses:
            if not 0 <= start < end:
                raise ValueError(f"button press ({start}, {end}) must have 0 <= start < end")
        return self

    def subject(self) -> SimulatedSubject:
        return SimulatedSubject(self.subject_seed, self.effects)

    def task(self, timing: TaskTiming | None = None) -> FunctionalTask:
        """The same task for every method: seeded by the subject alone."""
        rng = np.random.default_rng([self.subject_seed, TASK_STREAM])
        return pick_and_handover(self.cycles, rng, timing)


@dataclass(frozen=True)
class MethodRun:
    """One method's closed-loop run: its trace, its scores and the wall time it took
    (calibration, training and the loop)."""

    method: Method
    trace: TrialTrace
    score: TrialScore
    wall_s: float


def calibration(subject: SimulatedSubject, method: Method) -> Recording:
    """The labelled calibration recording ``method`` trains on, performed open loop."""
    script: ProtocolScript = "complete" if method == "se-full" else "abbreviated"
    protocol = subject.protocol(script, recording=RECORDING)
    streams = subject.perform(protocol, recording=RECORDING)
    return streams_to_recording(streams, f"s{subject.seed}-{script}-r{RECORDING}")


def tendon_range(subject: SimulatedSubject) -> TendonRange:
    motor = subject.parameters.motor
    return TendonRange(motor.extended_counts, motor.retracted_counts)


def mode_of(behaviour: Behaviour) -> int:
    """The ``C`` frame's motor mode for what the bridge decided."""
    if behaviour.hold:
        return MOTOR_HOLD
    return MOTOR_RETRACT if behaviour.command == MotorCommand.RETRACT_TENDON else MOTOR_EXTEND


class _Recorder:
    """The per-tick arrays of a run, filled by tick index (features of a tick may arrive
    one block after its sensors)."""

    def __init__(self, ticks: int) -> None:
        size = ticks + 2
        self.ticks = ticks
        self.true_intents = np.zeros(size, dtype=np.int8)
        self.intents = np.zeros(size, dtype=np.int8)
        self.confidences = np.zeros((size, 3))
        self.commands = np.full(size, HOLD, dtype=np.int8)
        self.drives = np.full(size, HOLD, dtype=np.int8)
        self.encoder = np.zeros(size)
        self.joint = np.zeros(size)
        self.pressure = np.zeros(size)
        self.emg = np.zeros((size, 8))
        self.button = np.zeros(size, dtype=bool)
        self.update_ticks: list[int] = []
        self.features_done = 0

    def trace(self, method: Method, stream: DeviceStream) -> TrialTrace:
        n = self.ticks
        return TrialTrace(
            method=method,
            true_intents=self.true_intents[:n].copy(),
            intents=self.intents[:n].copy(),
            confidences=self.confidences[:n].copy(),
            commands=self.commands[:n].copy(),
            drives=self.drives[:n].copy(),
            encoder_counts=self.encoder[:n].copy(),
            joint_angle_rad=self.joint[:n].copy(),
            pressure_n=self.pressure[:n].copy(),
            emg=self.emg[:n].copy(),
            button=self.button[:n].copy(),
            update_ticks=tuple(t for t in self.update_ticks if t < n),
            oracle_updates=stream.oracle.oracle_updates,
            realignments=len(stream.realignments),
        )


class ClosedLoop:
    """One device in closed loop with the subject wearing it, for one model."""

    def __init__(
        self,
        model: Model,
        subject: SimulatedSubject,
        *,
        thresholds: Thresholds | None = None,
        button_presses: Sequence[tuple[float, float]] = (),
    ) -> None:
        self.model = model
        self.generator: SessionGenerator = subject.generator(
            script="free", recording=RECORDING, motor_control="device"
        )
        spec = FeatureSpec(emg_kind="envelope", motor=True, joint_angle=True, pressure=True)
        self._assembler = FeatureAssembler(spec)
        self._columns = [spec.feature_names.index(name) for name in model.feature_names]
        config = model.document.algorithm
        if thresholds is not None:
            config = config.model_copy(update={"thresholds": thresholds})
        self.stream = DeviceStream(model.ensemble, config, model.new_aligner())
        self.safety = MotorSafety(model_version=model.version)
        self.firmware = Firmware()
        self._model_version = model.version
        self._model_changes = 0
        self._presses = tuple((round(a / TICK_S), round(b / TICK_S)) for a, b in button_presses)
        self._button = False
        self._frame_seq = 0
        self._override_seq = 0
        self._previous_encoder: float | None = None

    def run(self, task: FunctionalTask) -> TrialTrace:
        """``task`` from its start: one 10 ms block per loop until every tick has features."""
        record = _Recorder(task.ticks)
        steps = [s.step for s in task.steps]
        block = 0
        while record.features_done < task.ticks:
            now_ns = block * TICK_PERIOD_NS
            steps = self._cue(steps, now_ns)
            self._press_button(block, record)
            drive = self.firmware.drive(now_ns // 1_000)
            self.generator.drive_motor(drive)
            if block < record.drives.shape[0]:
                record.drives[block] = _CODE_OF_DRIVE[drive]
            ticks = self._sense(self.generator.next_block(TICK_S), block, record)
            done_ns = now_ns + TICK_PERIOD_NS  # the block's samples are all in
            for tick in ticks:
                self._infer(tick, done_ns, record)
            self.safety.tick(done_ns)
            self._send_command(done_ns)
            block += 1
        return record.trace(self.model.document.method, self.stream)

    def _cue(self, steps: list[ProtocolStep], now_ns: int) -> list[ProtocolStep]:
        """The subject takes up the task's next step when its time comes."""
        if steps and steps[0].start_ns == now_ns:
            self.generator.follow(steps[0])
            return steps[1:]
        return steps

    def _press_button(self, block: int, record: _Recorder) -> None:
        """The emergency button: wired to the firmware, and reported to the host (the
        gateway publishes it as an ``Override`` for the bridge)."""
        pressed = any(start <= block < end for start, end in self._presses)
        if block < record.button.shape[0]:
            record.button[block] = pressed
        if pressed == self._button:
            return
        self._button = pressed
        self.firmware.button_pressed = pressed
        self.safety.override(
            Override(
                device=DEVICE,
                seq=self._override_seq,
                pressed=pressed,
                wall_time_ns=block * TICK_PERIOD_NS,
            ),
            "button",
        )
        self._override_seq += 1

    def _sense(self, streams: SimulatedStreams, block: int, record: _Recorder) -> list[FeatureTick]:
        """Push one block's samples in the gateway's order (the 100 Hz sensors before EMG
        of the same time); the bridge checks each encoder reading against its limits."""
        assembler = self._assembler
        motor = np.asarray(streams.motor.values, dtype=np.float64)
        joint = np.asarray(streams.joint_angle.values, dtype=np.float64)
        pressure = np.asarray(streams.pressure.values, dtype=np.float64)
        times = np.asarray(streams.motor.times_ns).tolist()
        for i, time_ns in enumerate(times):  # the three share the 100 Hz tick grid
            assembler.push_motor(time_ns, float(motor[i]))
            assembler.push_joint_angle(time_ns, float(joint[i]))
            assembler.push_pressure(time_ns, float(pressure[i]))
            self._read_encoder(float(motor[i]))
        if block < record.true_intents.shape[0]:
            record.true_intents[block] = streams.labels.intents[0]
            record.encoder[block] = motor[0]
            record.joint[block] = joint[0]
            record.pressure[block] = pressure[0]
        ticks: list[FeatureTick] = []
        emg = np.asarray(streams.emg.values, dtype=np.float64)
        for time_ns, frame in zip(np.asarray(streams.emg.times_ns).tolist(), emg, strict=True):
            ticks += assembler.push_emg(time_ns, frame)
        return ticks

    def _read_encoder(self, position: float) -> None:
        previous = position if self._previous_encoder is None else self._previous_encoder
        self.safety.reading(MotorReading(position, (position - previous) / TICK_S))
        self._previous_encoder = position

    def _infer(self, tick: FeatureTick, now_ns: int, record: _Recorder) -> None:
        """One tick through the engine and the bridge's rule, as the services run them."""
        features = self.model.standardiser.transform(tick.features[self._columns])
        self.safety.features(tick.tick_time_ns)
        output: TickOutput = self.stream.step(features)
        message = IntentMessage(
            device=DEVICE,
            seq=tick.tick_index,
            sensor_time_ns=tick.tick_time_ns,
            intent=output.intent,
            ensemble_probabilities=output.ensemble.tolist(),
            model_version=self._model_version,
            config_version=0,
            oracle_updates=self.stream.oracle.oracle_updates,
        )
        changes = self.stream.oracle.oracle_updates + len(self.stream.realignments)
        if changes != self._model_changes:  # a new model version, in force from the next tick
            self._model_changes = changes
            self._model_version += 1
            self.safety.model(self._model_version, now_ns=now_ns)
            record.update_ticks.append(tick.tick_index)
        self.safety.intent(message, received_ns=now_ns, now_ns=now_ns)
        index = tick.tick_index
        if index < record.intents.shape[0]:
            behaviour = self.safety.behaviour
            record.intents[index] = int(output.intent)
            record.confidences[index] = output.ensemble
            record.commands[index] = HOLD if behaviour.hold else int(behaviour.command)
            record.emg[index] = tick.features[:8]
        record.features_done = max(record.features_done, index + 1)

    def _send_command(self, now_ns: int) -> None:
        """The bridge's decision down the serial line: a ``C`` frame every block, which is
        also the firmware's heartbeat."""
        mode = mode_of(self.safety.behaviour)
        frame = encode_frame("C", self._frame_seq, now_ns // 1_000, (mode,))
        self.firmware.receive(frame, now_ns // 1_000)
        self._frame_seq += 1


def run_method(config: TrialConfig, method: Method, timing: TaskTiming | None = None) -> MethodRun:
    """Calibrate, train and run ``method`` through the task (``timing`` for short tests)."""
    started = time.perf_counter()
    subject = config.subject()
    model = train(method, calibration(subject, method), seed=config.seed)
    loop = ClosedLoop(
        model, subject, thresholds=config.thresholds, button_presses=config.button_presses
    )
    task = config.task(timing)
    trace = loop.run(task)
    score = score_trial(trace, task, tendon_range(subject))
    return MethodRun(method, trace, score, time.perf_counter() - started)
