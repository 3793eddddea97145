"""The simulated subject following live cues (``SessionGenerator.follow``, the gateway's
``CueFollowingSource``): it performs each cue from its time, the motor moves as the cue's
step says, and it returns to free practice after the final cue."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from pydantic import ValidationError

from orthosis.intents import Intent, MotorCommand
from orthosis.protocols import Condition, ProtocolStep
from orthosis.sim.simulated_subject import SimulatedSubject
from orthosis.wire.messages import Cue
from orthosis_services.gateway.settings import GatewaySettings
from orthosis_services.gateway.simulated_source import CueFollowingSource
from orthosis_services.gateway.sources import EmgReading, LabelReading, ScalarReading

MS = 1_000_000
S = 1_000 * MS


def step(start_ns: int, instruction: Intent, motor: MotorCommand | None = None) -> ProtocolStep:
    return ProtocolStep(
        start_ns, 4 * S, Condition.ARM_OFF_TABLE_MOTOR_ON, "cue", instruction, instruction,
        motor, None if motor is None else 1 * S,
    )  # fmt: skip


def test_follow_performs_each_cue_from_its_time() -> None:
    generator = SimulatedSubject(3).generator(script="free")
    generator.next_block(1.0)
    generator.follow(step(1 * S, Intent.OPEN, MotorCommand.RETRACT_TENDON))
    opened = generator.next_block(3.0)
    assert set(opened.labels.intents.tolist()) == {int(Intent.OPEN)}
    # The motor retracts from the command at 2 s (1 s after the cue), not before.
    before = opened.motor.values[np.asarray(opened.motor.times_ns) < 2 * S]  # type: ignore[index]
    assert float(np.max(before)) < 100.0
    assert float(np.asarray(opened.motor.values)[-1]) > 5_000.0
    generator.follow(step(4 * S, Intent.CLOSE, MotorCommand.EXTEND_TENDON))
    closed = generator.next_block(1.0)
    assert set(closed.labels.intents.tolist()) == {int(Intent.CLOSE)}


def test_follow_refuses_a_time_already_produced() -> None:
    generator = SimulatedSubject(3).generator(script="free")
    generator.next_block(1.0)
    with pytest.raises(ValueError, match="before the next block"):
        generator.follow(step(500 * MS, Intent.OPEN))


class _Report:
    def __init__(self) -> None:
        self.notices: list[str] = []

    def problem(self, reason: str, text: str, *, count: int = 1) -> None:
        raise AssertionError(f"unexpected problem {reason}: {text}")

    def notice(self, kind: str, text: str, *, severity: str = "info") -> None:
        self.notices.append(kind)


def cue(seq: int, instruction: Intent, sensor_time_ns: int, *, final: bool = False) -> Cue:
    return Cue(
        device="d1", calibration_id="c1", seq=seq, protocol="test", step=seq, steps=2,
        condition=3, text="cue", instruction=instruction, label=instruction,
        duration_ns=2 * S, sensor_time_ns=sensor_time_ns, wall_time_ns=0, final=final,
    )  # fmt: skip


def test_the_source_follows_cues_and_yields_no_labels() -> None:
    source = CueFollowingSource(5, duration_s=6.0)
    report = _Report()
    readings = source.readings(threading.Event(), report)
    source.follow_cue(cue(0, Intent.CLOSE, 0))
    emg: list[EmgReading] = []
    for reading in readings:
        if isinstance(reading, EmgReading):
            emg.append(reading)
            if reading.sensor_time_ns >= 2 * S - 20 * MS:
                break
    assert source.cues_followed == 1
    source.follow_cue(cue(1, Intent.RELAX, 2 * S, final=True))
    rest = list(readings)
    assert not any(isinstance(r, LabelReading) for r in rest)
    assert any(isinstance(r, ScalarReading) for r in rest)
    assert report.notices == ["calibration_cues_ended"]
    closing = np.array([r.emg for r in emg[-50:]]).mean()
    relaxed = np.array([r.emg for r in rest if isinstance(r, EmgReading)][50:100]).mean()
    assert closing > 1.5 * relaxed  # the subject closed its hand, then relaxed


def test_follow_cues_is_only_for_the_free_simulated_subject() -> None:
    assert GatewaySettings(devices=["d1"], follow_cues=True).follow_cues
    for wrong in ({"script": "abbreviated"}, {"source": "csv", "recordings": ["x.csv"]}):
        with pytest.raises(ValidationError, match="follow-cues"):
            GatewaySettings(devices=["d1"], follow_cues=True, **wrong)
