"""One emulated orthosis worn by one simulated subject: its microcontroller (``Firmware``),
its serial line (``DevicePort``), and the subject, whose fingers and EMG follow the motor the
firmware actually drives (``SessionGenerator`` with ``motor_control="device"``).

Each ``tick`` is one 10 ms step of the device's clock: read what the host sent, let the
firmware decide the motor's drive, advance subject and motor by one tick, send the frames.
The subject follows the calibration cues when they come and practises freely otherwise
(``CueFollowingSource``); what it really intends is returned for the simulation-truth topic.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis.features.feature_stage import EmgKind
from orthosis.intents import Intent
from orthosis_services.device_emulator.device_port import DevicePort
from orthosis_services.device_emulator.firmware import Firmware
from orthosis_services.device_emulator.uplink import Uplink
from orthosis_services.gateway.simulated_source import CueFollowingSource
from orthosis_services.gateway.sources import SourceReport

TICK_US = TICK_PERIOD_NS // 1_000


@dataclass(frozen=True)
class TickTruth:
    """What the subject really did in one tick: for the simulation-truth topic."""

    sensor_time_ns: int
    intent: Intent
    motor_position_counts: float


class EmulatedOrthosis:
    """The device without its port: bytes from the host in, bytes to the host out, one tick
    at a time. Deterministic: the same seed and the same host bytes at the same ticks give
    the same bytes out."""

    def __init__(
        self, seed: int, *, emg_kind: EmgKind = "envelope", heartbeat_timeout_us: int
    ) -> None:
        self.firmware = Firmware(heartbeat_timeout_us=heartbeat_timeout_us)
        self.subject = CueFollowingSource(seed, emg_kind=emg_kind, motor_control="device")
        self._uplink = Uplink()
        self.ticks = 0
        self.boot_frame = self._uplink.boot(0)

    @property
    def time_us(self) -> int:
        """The device's clock: microseconds since power-up, at the start of the next tick."""
        return self.ticks * TICK_US

    def tick(self, received: bytes, report: SourceReport) -> tuple[bytes, TickTruth]:
        """One tick: take what the host sent, drive the motor, send the tick's frames."""
        now_us = self.time_us
        self.firmware.receive(received, now_us)
        self.subject.generator.drive_motor(self.firmware.drive(now_us))
        streams = self.subject.next_block(1, report)
        sent = self._uplink.tick(
            streams, button_pressed=self.firmware.button_pressed,
            status=self.firmware.status(now_us),
        )  # fmt: skip
        self.ticks += 1
        truth = TickTruth(
            sensor_time_ns=int(streams.labels.tick_times_ns[0]),
            intent=Intent(int(streams.labels.intents[0])),
            motor_position_counts=float(np.asarray(streams.motor.values)[0]),
        )
        return sent, truth


class EmulatedDevice:
    """An ``EmulatedOrthosis`` on its serial port."""

    def __init__(
        self,
        device: str,
        seed: int,
        link: Path,
        *,
        emg_kind: EmgKind = "envelope",
        heartbeat_timeout_us: int,
    ) -> None:
        self.device = device
        self.orthosis = EmulatedOrthosis(
            seed, emg_kind=emg_kind, heartbeat_timeout_us=heartbeat_timeout_us
        )
        self.firmware = self.orthosis.firmware
        self.subject = self.orthosis.subject
        self.port = DevicePort(link)
        self.port.write(self.orthosis.boot_frame)

    def tick(self, report: SourceReport) -> TickTruth:
        sent, truth = self.orthosis.tick(self.port.read(), report)
        self.port.write(sent)
        return truth

    def unplug(self) -> None:
        self.port.unplug()

    def replug(self) -> None:
        self.port.plug()

    def close(self) -> None:
        self.port.close()
