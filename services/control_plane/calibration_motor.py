"""The protocol's motor command during a calibration, as the motor bridge wants it: repeated
every ``HEARTBEAT_S`` (below the bridge's 100 ms watchdog timeout) by a thread of its own, so
that handling the sensor stream never delays it, and ended with ``active=False``."""

from __future__ import annotations

import threading
import time

import zenoh

from orthosis.intents import INITIAL_MOTOR_COMMAND, MotorCommand
from orthosis.wire import keys
from orthosis.wire.messages import CalibrationMotorCommand
from orthosis_services.bus import Delivery, TypedPublisher

HEARTBEAT_S = 0.02


class MotorHeartbeat:
    """Publishes ``CalibrationMotorCommand``s of one calibration on
    ``keys.calibration_motor``; ``seq`` continues from ``seq_start``."""

    def __init__(
        self, session: zenoh.Session, device: str, calibration_id: str, *, seq_start: int
    ) -> None:
        self.device = device
        self.calibration_id = calibration_id
        self._publisher = TypedPublisher(
            session, keys.calibration_motor(device), CalibrationMotorCommand, Delivery.COMMAND
        )
        self._command = INITIAL_MOTOR_COMMAND
        self._seq = seq_start
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stopping = False
        self._thread = threading.Thread(
            target=self._beat, name=f"calibration motor {device}", daemon=True
        )

    @property
    def next_seq(self) -> int:
        with self._lock:
            return self._seq

    @property
    def current(self) -> MotorCommand:
        with self._lock:
            return self._command

    def start(self) -> None:
        self._thread.start()

    def command(self, command: MotorCommand) -> None:
        """From now on drive toward ``command`` (sent at once, then repeated)."""
        with self._lock:
            self._command = command
        self._wake.set()

    def stop(self) -> None:
        """End calibration control: the bridge holds the motor. Idempotent."""
        with self._lock:
            if self._stopping:
                return
            self._stopping = True
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join()
        try:
            self._send(active=False)
        finally:
            self._publisher.close()

    def _beat(self) -> None:
        while True:
            with self._lock:
                if self._stopping:
                    return
            self._send(active=True)
            self._wake.wait(HEARTBEAT_S)
            self._wake.clear()

    def _send(self, *, active: bool) -> None:
        with self._lock:
            seq, command = self._seq, self._command
            self._seq += 1
        self._publisher.put(
            CalibrationMotorCommand(
                device=self.device,
                calibration_id=self.calibration_id,
                seq=seq,
                active=active,
                command=command,
                wall_time_ns=time.time_ns(),
            )
        )
