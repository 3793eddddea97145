"""What the motor bridge's tests share: the bridge started as a real process, what it
publishes collected from before it starts, and a model queryable answered by the test."""

from __future__ import annotations

import queue
import threading

import zenoh

from orthosis.intents import MotorCommand
from orthosis.wire import keys
from orthosis.wire.messages import (
    Event,
    Message,
    ModelAnnouncement,
    MotorCommandMessage,
    MotorState,
    encode,
)
from tests.integration.conftest import Collect, Collector, ServiceProcess, StartService, put_message

RETRACT, EXTEND = MotorCommand.RETRACT_TENDON, MotorCommand.EXTEND_TENDON


def put(session: zenoh.Session, key: str, message: Message | bytes) -> None:
    put_message(session, key, message)


class Bridge:
    """What one device's bridge publishes, collected from before it starts."""

    def __init__(self, collect: Collect, device: str) -> None:
        self.device = device
        self.commands: Collector[MotorCommandMessage] = collect(
            keys.motor_command(device), MotorCommandMessage
        )
        self.states: Collector[MotorState] = collect(keys.motor_state(device), MotorState)
        self.events: Collector[Event] = collect(keys.events(device), Event)

    def command_for(self, seq: int, *, source: str = "classifier") -> MotorCommandMessage:
        return self.commands.expect(
            lambda m: m.seq == seq and m.source == source, what=f"{source} command for seq {seq}"
        )

    def event(self, kind: str, **details: object) -> Event:
        return self.events.expect(
            lambda e: e.kind == kind and all(e.details.get(k) == v for k, v in details.items()),
            what=f"{kind} event {details}",
        )


def model_announcement(version: int, *, device: str = "d1") -> ModelAnnouncement:
    return ModelAnnouncement(
        device=device, model_version=version, oracle_updates=version, sensor_time_ns=0, tick=0,
        model={},
    )  # fmt: skip


class ModelServer:
    """A queryable on ``keys.model`` as inference and oracle serve it, answering from a thread
    of ours (never a Zenoh callback) with ``version``; ``queries`` gets each version answered."""

    def __init__(self, session: zenoh.Session, version: int, *, device: str = "d1") -> None:
        self.version = version
        self.queries: queue.Queue[int] = queue.Queue()
        self._device = device
        self._queryable = session.declare_queryable(
            keys.model(device), zenoh.handlers.FifoChannel(8)
        )
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        try:
            for query in self._queryable.handler:
                version = self.version
                with query:
                    query.reply(
                        keys.model(self._device),
                        encode(model_announcement(version, device=self._device)),
                    )
                self.queries.put(version)
        except zenoh.ZError:
            pass

    def next_query(self, timeout_s: float = 10.0) -> int:
        """The version answered to the next query; fails if none comes within ``timeout_s``."""
        try:
            return self.queries.get(timeout=timeout_s)
        except queue.Empty:
            raise AssertionError(
                f"no query on {keys.model(self._device)} in {timeout_s} s"
            ) from None

    def close(self) -> None:
        self._queryable.undeclare()  # type: ignore[no-untyped-call]  # stub lacks "-> None"
        self._thread.join(5.0)


def start_bridge(start_service: StartService, devices: list[str], *args: str) -> ServiceProcess:
    """Start a bridge accepting model version 1. Its watchdog waits 5 s unless ``args`` say
    otherwise (a later option wins), so only the watchdog tests see holds between intents."""
    device_args = [arg for device in devices for arg in ("--device", device)]
    return start_service(
        "motor_bridge", "motor_bridge", devices, *device_args, "--model-version", "1",
        "--no-query-model", "--watchdog-timeout-ms", "5000", *args,
    )  # fmt: skip
