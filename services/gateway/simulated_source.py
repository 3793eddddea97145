"""The simulated subject (``orthosis.sim.simulated_subject``) as a sensor source, streamed block by
block so that a free session can run for ever with constant memory; or following the
calibration cues on the bus, so that a calibration runs end to end against it."""

from __future__ import annotations

import dataclasses
import threading
from collections import deque
from collections.abc import Iterator

import numpy as np

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis.features.feature_stage import EmgKind
from orthosis.intents import Intent
from orthosis.protocols import CUES, NS_PER_S, Condition, ProtocolStep, free_steps
from orthosis.sim.simulated_subject import (
    MotorControl,
    Script,
    SimulatedStreams,
    SimulatedSubject,
)
from orthosis.wire.keys import Modality
from orthosis.wire.messages import Cue
from orthosis_services.gateway.sources import (
    EmgReading,
    LabelReading,
    Reading,
    ScalarReading,
    SourceReport,
)

BLOCK_S = 1.0


def readings_of(streams: SimulatedStreams) -> list[Reading]:
    """A block's samples as readings in sensor-time order, non-EMG before EMG at equal times
    (labels with the 100 Hz sensors)."""
    timed: list[tuple[int, int, Reading]] = []
    scalar_streams = (
        (Modality.MOTOR, streams.motor),
        (Modality.IMU, streams.joint_angle),
        (Modality.PRESSURE, streams.pressure),
    )
    for modality, stream in scalar_streams:
        for time_ns, value in zip(
            np.asarray(stream.times_ns).tolist(), np.asarray(stream.values).tolist(), strict=True
        ):
            timed.append((time_ns, 0, ScalarReading(time_ns, modality, value)))
    labels = streams.labels
    for time_ns, intent in zip(labels.tick_times_ns.tolist(), labels.intents.tolist(), strict=True):
        timed.append((time_ns, 0, LabelReading(time_ns, Intent(intent))))
    emg_times = np.asarray(streams.emg.times_ns).tolist()
    for time_ns, frame in zip(emg_times, np.asarray(streams.emg.values).tolist(), strict=True):
        timed.append((time_ns, 1, EmgReading(time_ns, streams.emg_kind, tuple(frame))))
    timed.sort(key=lambda item: (item[0], item[1]))  # stable: keeps the modality order
    return [reading for _, _, reading in timed]


def block_ticks(block_s: float, duration_s: float | None, stop: threading.Event) -> Iterator[int]:
    """Ticks per generated block of ``block_s``, until ``stop`` or ``duration_s`` of sensor
    time (None: endless); the last block is cut to what remains."""
    block = round(block_s * 100)
    remaining = None if duration_s is None else round(duration_s * 100)
    while not stop.is_set():
        if remaining is None:
            yield block
            continue
        if remaining <= 0:
            return
        ticks = min(block, remaining)
        remaining -= ticks
        yield ticks


class SimulatedSource:
    """Subject ``seed``'s session; endless unless ``duration_s`` is given (for the
    abbreviated script the default is the protocol's own length)."""

    live = False

    def __init__(
        self,
        seed: int,
        *,
        script: Script = "free",
        emg_kind: EmgKind = "envelope",
        duration_s: float | None = None,
    ) -> None:
        self._subject = SimulatedSubject(seed)
        self._generator = self._subject.generator(script=script, emg_kind=emg_kind)
        if duration_s is None and script == "abbreviated":
            duration_s = self._subject.abbreviated_duration_s
        self._duration_s = duration_s
        self.description = f"simulated subject {seed} ({script}, EMG {emg_kind})"

    def readings(self, stop: threading.Event, report: SourceReport) -> Iterator[Reading]:
        for ticks in block_ticks(BLOCK_S, self._duration_s, stop):
            yield from readings_of(self._generator.next_block(ticks / 100))

    def close(self) -> None:
        """Nothing to release."""


CUE_BLOCK_S = 0.05  # a cue is taken up within 50 ms of sensor time
CUE_LAPSE_NS = 2 * NS_PER_S  # silence after a step's end that ends a calibration
_FREE_AFTER_CUES = 0xC0E  # stream key of the free practice resumed after a calibration


class CueFollowingSource:
    """Subject ``seed`` practising freely until calibration cues arrive (``follow_cue``,
    from the gateway's subscription to ``keys.cue``); then the subject performs each cue
    from its sensor time (or the next block, if that has passed) until the next one, and
    the simulated motor moves as the cue's protocol step says (``motor_control="script"``)
    or where the device drives it (``"device"``: the device emulator's closed loop). After
    the final cue, or ``CUE_LAPSE_NS`` past a step's end without another, it relaxes for one
    step and returns to free practice. Labels are the runner's to publish, so this source
    yields none."""

    live = False

    def __init__(
        self,
        seed: int,
        *,
        emg_kind: EmgKind = "envelope",
        duration_s: float | None = None,
        motor_control: MotorControl = "script",
    ) -> None:
        self.generator = SimulatedSubject(seed).generator(
            script="free", emg_kind=emg_kind, motor_control=motor_control
        )
        self._free: Iterator[ProtocolStep] | None = None
        self._free_rng = np.random.default_rng([seed, _FREE_AFTER_CUES])
        self._free_until_ns = 0
        self._cues: deque[Cue] = deque()
        self._lock = threading.Lock()
        self._calibration_ends_ns: int | None = None  # while following a calibration
        self._duration_s = duration_s
        self.cues_followed = 0
        self.description = f"simulated subject {seed} (following cues, EMG {emg_kind})"

    def follow_cue(self, cue: Cue) -> None:
        """Take ``cue`` up at the next block; safe from any thread."""
        with self._lock:
            self._cues.append(cue)

    def readings(self, stop: threading.Event, report: SourceReport) -> Iterator[Reading]:
        for ticks in block_ticks(CUE_BLOCK_S, self._duration_s, stop):
            block = self.next_block(ticks, report)
            yield from (r for r in readings_of(block) if not isinstance(r, LabelReading))

    def next_block(self, ticks: int, report: SourceReport) -> SimulatedStreams:
        """The next ``ticks`` ticks, after taking up the cues that arrived (labels included:
        the device emulator publishes them as simulation truth)."""
        self._take_up_cues(report)
        return self.generator.next_block(ticks / 100)

    def _take_up_cues(self, report: SourceReport) -> None:
        now_ns = self.generator.time_ns
        with self._lock:
            cues = list(self._cues)
            self._cues.clear()
        for cue in cues:
            start_ns = max(-(-cue.sensor_time_ns // TICK_PERIOD_NS) * TICK_PERIOD_NS, now_ns)
            if cue.final:
                self._relax_then_practise(start_ns, cue.text)
                report.notice("calibration_cues_ended", f"{cue.calibration_id}: {cue.text}")
                continue
            delay = cue.motor_delay_ns
            if delay is not None:  # keep the command inside the step, on the grid
                delay = min(delay // TICK_PERIOD_NS * TICK_PERIOD_NS, cue.duration_ns - 1)
                delay = max(delay // TICK_PERIOD_NS * TICK_PERIOD_NS, 0)
            duration = max(cue.duration_ns // TICK_PERIOD_NS, 1) * TICK_PERIOD_NS
            self.generator.follow(
                ProtocolStep(
                    start_ns=start_ns,
                    duration_ns=duration,
                    condition=Condition(cue.condition),
                    cue=cue.text,
                    instruction=cue.instruction,
                    label=cue.label,
                    motor_command=cue.motor_command if delay is not None else None,
                    motor_delay_ns=delay if cue.motor_command is not None else None,
                )
            )
            self.cues_followed += 1
            self._calibration_ends_ns = start_ns + duration + CUE_LAPSE_NS
        if self._calibration_ends_ns is not None:
            if now_ns >= self._calibration_ends_ns:
                self._relax_then_practise(now_ns, CUES[Intent.RELAX])
                report.notice("calibration_cues_lapsed", "no cue for too long: free practice")
            return
        if self._free is not None and now_ns >= self._free_until_ns:
            step = next(self._free)
            self.generator.follow(dataclasses.replace(step, start_ns=now_ns))
            self._free_until_ns = now_ns + step.duration_ns

    def _relax_then_practise(self, start_ns: int, text: str) -> None:
        """Relax for three seconds, the motor left where the calibration left it (the
        bridge holds it), then free practice."""
        self._calibration_ends_ns = None
        hold_ns = 3 * NS_PER_S
        self.generator.follow(
            ProtocolStep(
                start_ns, hold_ns, Condition.ARM_OFF_TABLE_MOTOR_ON, text, Intent.RELAX,
                Intent.RELAX,
            )
        )  # fmt: skip
        self._free = free_steps(self._free_rng)
        self._free_until_ns = start_ns + hold_ns

    def close(self) -> None:
        """Nothing to release."""
