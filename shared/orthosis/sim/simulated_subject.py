"""The simulated stroke subject wearing the orthosis, for the synthetic experiment, demos and
tests: seeded, deterministic sensor streams (EMG, motor, joint angle, fingertip pressure)
with ground-truth labels, performing a protocol of ``orthosis.protocols`` or an endless free
sequence of holds.

The pieces: ``simulated_subject`` (per-subject physiology), ``drift_effects`` (what can be
switched off, and the armband's placement per recording), ``simulated_session`` (the
block-by-block engine). docs/simulator.md explains every effect and its size.

Seeds: the physiology comes from ``np.random.default_rng(seed)``; the protocol's timing, the
subject's reactions, the noise and the armband's placement of recording ``k`` from their
own generators keyed by (seed, script, k), so a session made block by block
(``SessionGenerator.next_block``) equals one made at once, and recordings of one subject
differ as repeated recordings do. A calibration and a free session with the same
``recording`` share the armband's placement: the same wearing.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable
from typing import Literal

import numpy as np

from orthosis.features.feature_stage import EmgKind, FeatureSpec, assemble_features
from orthosis.protocols import (
    ProtocolStep,
    ScriptedSession,
    abbreviated_protocol,
    complete_protocol,
    free_steps,
)
from orthosis.recording import Recording
from orthosis.sim.drift_effects import Placement, SimulatorEffects, subject_with_effects
from orthosis.sim.simulated_session import (
    STEP_NS,
    STEP_S,
    LabelStream,
    MotorControl,
    SessionGenerator,
    SimulatedStreams,
)
from orthosis.sim.subject_physiology import SubjectParameters

__all__ = [
    "STEP_NS",
    "STEP_S",
    "LabelStream",
    "MotorControl",
    "ProtocolScript",
    "Script",
    "SessionGenerator",
    "SimulatedStreams",
    "SimulatedSubject",
    "SimulatorEffects",
    "SubjectParameters",
    "calibration_recording",
    "streams_to_recording",
]

Script = Literal["free", "abbreviated", "complete"]
ProtocolScript = Literal["abbreviated", "complete"]
_SCRIPT_CODES: dict[str, int] = {"free": 1, "abbreviated": 2, "complete": 3}
_PROTOCOL, _PLACEMENT = 0, 4  # generator streams besides the session's own (1-3)


def _script_code(name: str) -> int:
    """A stable number for a script's name (custom protocols get a checksum)."""
    return _SCRIPT_CODES.get(name, zlib.crc32(name.encode()) + len(_SCRIPT_CODES) + 1)


class SimulatedSubject:
    """One simulated subject; its physiology is drawn from ``np.random.default_rng(seed)``.

    ``physiology`` holds every drawn parameter; ``parameters`` the same with the effects
    that ``effects`` switches off removed (the ones the sessions use).
    """

    def __init__(self, seed: int, effects: SimulatorEffects | None = None) -> None:
        self.seed = seed
        self.effects = effects if effects is not None else SimulatorEffects()
        self.physiology = SubjectParameters.draw(np.random.default_rng(seed))
        self.parameters = subject_with_effects(self.physiology, self.effects)

    def protocol(self, script: ProtocolScript, *, recording: int = 0) -> ScriptedSession:
        """The protocol of ``recording`` as the experimenter times it (seeded)."""
        rng = np.random.default_rng([self.seed, _script_code(script), recording, _PROTOCOL])
        return abbreviated_protocol(rng) if script == "abbreviated" else complete_protocol(rng)

    @property
    def abbreviated_duration_s(self) -> float:
        """Length of this subject's abbreviated protocol (recording 0; always equal)."""
        return self.protocol("abbreviated").duration_s

    def placement(self, recording: int) -> Placement:
        """The armband's seat and migration during ``recording``."""
        rng = np.random.default_rng([self.seed, 0, recording, _PLACEMENT])
        return Placement.draw(rng, self.effects)

    def generator(
        self,
        *,
        start_time_ns: int = 0,
        script: Script = "free",
        emg_kind: EmgKind = "envelope",
        recording: int = 0,
        motor_control: MotorControl = "script",
    ) -> SessionGenerator:
        """A session to be produced block by block (``next_block``), e.g. for streaming.
        The abbreviated and complete scripts end relaxed and then stay so. With
        ``motor_control="device"`` the subject wears a device that moves the motor
        (``SessionGenerator.drive_motor``); the script's motor commands are ignored."""
        code = _script_code(script)
        if script == "free":
            rng = np.random.default_rng([self.seed, code, recording, _PROTOCOL])
            steps: Iterable[ProtocolStep] = free_steps(rng)
        else:
            steps = self.protocol(script, recording=recording).steps
        return self._generator(steps, code, recording, emg_kind, start_time_ns, motor_control)

    def perform(
        self,
        protocol: ScriptedSession,
        *,
        recording: int = 0,
        emg_kind: EmgKind = "envelope",
        start_time_ns: int = 0,
    ) -> SimulatedStreams:
        """The whole of ``protocol`` performed as recording ``recording``."""
        code = _script_code(protocol.name)
        generator = self._generator(protocol.steps, code, recording, emg_kind, start_time_ns)
        return generator.next_block(protocol.duration_s)

    def session(
        self,
        duration_s: float,
        *,
        start_time_ns: int = 0,
        script: Script = "free",
        emg_kind: EmgKind = "envelope",
        recording: int = 0,
    ) -> SimulatedStreams:
        """The first ``duration_s`` seconds of a session, at once."""
        generator = self.generator(
            start_time_ns=start_time_ns, script=script, emg_kind=emg_kind, recording=recording
        )
        return generator.next_block(duration_s)

    def _generator(
        self,
        steps: Iterable[ProtocolStep],
        code: int,
        recording: int,
        emg_kind: EmgKind,
        start_time_ns: int,
        motor_control: MotorControl = "script",
    ) -> SessionGenerator:
        return SessionGenerator(
            self.parameters,
            steps,
            placement=self.placement(recording),
            seed=(self.seed, code, recording),
            emg_kind=emg_kind,
            start_time_ns=start_time_ns,
            motor_control=motor_control,
        )


def streams_to_recording(streams: SimulatedStreams, name: str) -> Recording:
    """Labelled features of every modality through
    ``orthosis.features.feature_stage.assemble_features``, the feature stage the live
    standardiser runs."""
    spec = FeatureSpec(emg_kind=streams.emg_kind, motor=True, joint_angle=True, pressure=True)
    features, tick_times = assemble_features(
        spec,
        streams.emg,
        motor=streams.motor,
        joint_angle=streams.joint_angle,
        pressure=streams.pressure,
    )
    positions = np.searchsorted(streams.labels.tick_times_ns, tick_times)
    return Recording(
        name=name,
        tick_time_ns=tick_times,
        features=features,
        feature_names=spec.feature_names,
        labels=streams.labels.intents[positions].copy(),
    )


def calibration_recording(seed: int, *, emg_kind: EmgKind = "envelope") -> Recording:
    """Subject ``seed``'s abbreviated protocol as a labelled recording, ready for
    ``orthosis.algorithm.methods.train``."""
    subject = SimulatedSubject(seed)
    streams = subject.perform(subject.protocol("abbreviated"), emg_kind=emg_kind)
    return streams_to_recording(streams, f"simulated-s{seed}-abbreviated")
