"""What a monitor on the bus sees of a running system, reduced as it arrives so that an
hour's run stays small: per device, every motor command (arrival, tick, source), the
latency of each classifier command from its tick's last sensor reading, the commands that
acted on stale intent, the safety events; and every presence change.

Sensor readings and motor commands and states are read from the batches the services
exchange (``keys.batches``), not from each device's own keys: subscribing to the per-device
copies made every publisher send them and this process decode each one (3,200 samples a
second at 4 devices), a load no clinic's monitor adds; at a lower priority than the
batches, they were also the first to be dropped and delayed, so the witness counted ticks
lost and commands late that the pipeline had not lost."""

from __future__ import annotations

import json
import threading
import time
from array import array
from collections import defaultdict, deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from orthosis.errors import InvalidInputError
from orthosis.wire import keys
from orthosis.wire.tick_batches import decode_batch

TICK_NS = 10_000_000
# A classifier command whose tick is this old when it arrives moved the motor on stale
# intent (the motor bridge's own watchdog is 100 ms). A tick's age is the arrival's wall
# time minus the tick's sensor time, less the device's clock offset: the smallest such
# difference any of its sensor readings showed (its fastest delivery).
# (The motor bridge estimates the same age with its own ``SensorClock``; the witness keeps
# an estimate of its own on purpose, so that it does not judge the bridge by the bridge's code.)
STALE_NS = 100_000_000
_EPOCH_RESTART_NS = 1_000_000_000  # sensor time this far back: the device restarted
SOURCES = ("classifier", "override", "watchdog", "calibration")
_RECENT_TICKS = 400  # sensor completions kept for latency (4 s of ticks per device)
# A command's trip from the bridge: since the moment the bridge commanded the motor (the
# command's ``wall_time_ns``; it may then wait in the bridge's batch until the round ends).
# Without that stamp: the fastest trip of the bridge's motor states (stamped when published)
# that arrived in this span before it, the least that can be subtracted.
_TRIP_SPAN_NS = 100_000_000


@dataclass
class DeviceRecord:
    """One device's motor commands (parallel arrays) and what was derived from them."""

    arrival_ns: array[int] = field(default_factory=lambda: array("q"))
    tick: array[int] = field(default_factory=lambda: array("q"))
    source: bytearray = field(default_factory=bytearray)  # index into SOURCES
    latency_arrival_ns: array[int] = field(default_factory=lambda: array("q"))
    latency_ms: array[float] = field(default_factory=lambda: array("d"))
    unsafe: list[dict[str, Any]] = field(default_factory=list)
    events: list[tuple[int, str, dict[str, Any]]] = field(default_factory=list)
    completed: dict[int, int] = field(default_factory=dict)  # tick → last sensor arrival
    clock_offset_ns: int | None = None  # min(arrival wall ns − sensor ns) this epoch
    newest_sensor_ns: int = 0
    oldest_command_ms: float = 0.0  # the largest age of a classifier command seen
    # (arrival, arrival − the bridge's wall_time_ns) of its recent motor states: how long
    # the bridge's messages take to reach the monitor now.
    bridge_trips: deque[tuple[int, int]] = field(default_factory=deque)


@dataclass(frozen=True)
class PresenceChange:
    arrival_ns: int
    device: str
    service: str
    alive: bool


class BusWitness:
    """Subscribes on ``session`` to the sensor and motor batches, every device's events and
    presence; ``close`` to stop. Thread-safe: Zenoh calls back on its own threads."""

    def __init__(self, session: zenoh.Session) -> None:
        self.devices: dict[str, DeviceRecord] = defaultdict(DeviceRecord)
        self.presence: list[PresenceChange] = []
        self.malformed = 0
        self._lock = threading.Lock()
        root = keys.ROOT
        self._subscribers = [
            session.declare_subscriber(keys.batches("sensors"), self._on_sensors),
            session.declare_subscriber(keys.batches("motor"), self._on_motor),
            session.declare_subscriber(f"{root}/*/events", self._on_event),
        ]
        self._presence = session.liveliness().declare_subscriber(
            f"{root}/*/alive/*", self._on_presence, history=True
        )

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()  # type: ignore[no-untyped-call]  # stub lacks "-> None"
        self._presence.undeclare()  # type: ignore[no-untyped-call]

    def snapshot(self) -> tuple[dict[str, DeviceRecord], list[PresenceChange]]:
        """The records so far (shared, not copied: read them once the witness is closed)."""
        with self._lock:
            return dict(self.devices), list(self.presence)

    def _items(self, sample: zenoh.Sample) -> list[tuple[str, str, dict[str, Any]]]:
        """A batch's messages as (device, topic, fields); each malformed one counted."""
        try:
            items = decode_batch(sample.payload.to_bytes())
        except InvalidInputError:
            self.malformed += 1
            return []
        decoded = []
        for item in items:
            if (message := self._loaded(item.payload)) is not None:
                decoded.append((item.device, item.topic, message))
        return decoded

    def _loaded(self, payload: bytes) -> dict[str, Any] | None:
        try:
            message = json.loads(payload)
        except ValueError:  # not JSON, or not UTF-8
            self.malformed += 1
            return None
        if not isinstance(message, dict):
            self.malformed += 1
            return None
        return message

    def _sensor_time_ns(self, message: dict[str, Any]) -> int | None:
        value = message.get("sensor_time_ns")
        if isinstance(value, int) and value >= 0:
            return value
        self.malformed += 1
        return None

    def _on_sensors(self, sample: zenoh.Sample) -> None:
        now = time.time_ns()
        for device, topic, message in self._items(sample):
            if not topic.startswith("sensors/"):
                continue  # labels and the simulation's true intent: not readings
            if (sensor_time_ns := self._sensor_time_ns(message)) is not None:
                self._sensor(device, sensor_time_ns, now)

    def _on_motor(self, sample: zenoh.Sample) -> None:
        now = time.time_ns()
        items = self._items(sample)
        # States first: a command's trip is judged by the newest states, its batch's included.
        for device, topic, message in items:
            if topic == "motor/state":
                self._motor_state(device, message, now)
        for device, topic, message in items:
            if topic != "motor/command":
                continue
            if (sensor_time_ns := self._sensor_time_ns(message)) is not None:
                self._command(device, message, sensor_time_ns, now)

    def _sensor(self, device: str, sensor_time_ns: int, now: int) -> None:
        tick = -(-sensor_time_ns // TICK_NS)  # the tick a reading completes
        with self._lock:
            record = self.devices[device]
            if sensor_time_ns < record.newest_sensor_ns - _EPOCH_RESTART_NS:
                record.clock_offset_ns = None  # a restarted device: a new clock
            record.newest_sensor_ns = sensor_time_ns
            offset = now - sensor_time_ns
            if record.clock_offset_ns is None or offset < record.clock_offset_ns:
                record.clock_offset_ns = offset
            completed = record.completed
            completed[tick] = max(completed.get(tick, now), now)
            if len(completed) > _RECENT_TICKS:
                for old in sorted(completed)[: len(completed) - _RECENT_TICKS]:
                    del completed[old]

    def _command(self, device: str, message: dict[str, Any], sensor_time_ns: int, now: int) -> None:
        tick = -(-sensor_time_ns // TICK_NS)
        source = str(message.get("source"))
        with self._lock:
            record = self.devices[device]
            record.arrival_ns.append(now)
            record.tick.append(tick)
            record.source.append(SOURCES.index(source) if source in SOURCES else 255)
            if source != "classifier":
                return
            if (completed := record.completed.get(tick)) is not None:
                record.latency_arrival_ns.append(now)
                record.latency_ms.append((now - completed) / 1e6)
            if record.clock_offset_ns is None:
                return
            age_ns = now - sensor_time_ns - record.clock_offset_ns
            record.oldest_command_ms = max(record.oldest_command_ms, age_ns / 1e6)
            if age_ns > STALE_NS:
                trip_ns = bridge_trip_ns(message, record.bridge_trips, now)
                record.unsafe.append(
                    {
                        "arrival_ns": now, "seq": message.get("seq"), "age_ms": age_ns / 1e6,
                        "trip_ms": trip_ns / 1e6, "age_at_bridge_ms": (age_ns - trip_ns) / 1e6,
                    }
                )  # fmt: skip

    def _motor_state(self, device: str, message: dict[str, Any], now: int) -> None:
        published_ns = message.get("wall_time_ns")
        if not isinstance(published_ns, int):
            self.malformed += 1
            return
        with self._lock:
            trips = self.devices[device].bridge_trips
            trips.append((now, now - published_ns))
            while trips[0][0] < now - _TRIP_SPAN_NS:
                trips.popleft()

    def _on_event(self, sample: zenoh.Sample) -> None:
        now = time.time_ns()
        try:
            device = keys.device_of(str(sample.key_expr))
        except InvalidInputError:
            self.malformed += 1
            return
        if (message := self._loaded(sample.payload.to_bytes())) is None:
            return
        with self._lock:
            self.devices[device].events.append(
                (now, str(message.get("kind")), dict(message.get("details") or {}))
            )

    def _on_presence(self, sample: zenoh.Sample) -> None:
        now = time.time_ns()
        parts = str(sample.key_expr).split("/")
        if len(parts) != 4:
            self.malformed += 1
            return
        with self._lock:
            self.presence.append(
                PresenceChange(now, parts[1], parts[3], sample.kind == zenoh.SampleKind.PUT)
            )


def bridge_trip_ns(
    command: dict[str, Any], bridge_trips: Iterable[tuple[int, int]], now: int
) -> int:
    """How long ago the bridge commanded the motor: from the command's own wall time, or (a
    bridge that does not stamp it) the fastest of its motor states' recent trips."""
    commanded_ns = command.get("wall_time_ns")
    if isinstance(commanded_ns, int):
        return now - commanded_ns
    trips = [trip for arrival, trip in bridge_trips if arrival >= now - _TRIP_SPAN_NS]
    return max(0, min(trips)) if trips else 0
