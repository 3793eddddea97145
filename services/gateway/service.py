"""The gateway service: one thread per device streams its source onto the bus — one topic
per modality, each with its own seq from 0, the source's sensor time, labels when the source
has them — paced as configured; the end of a finite source is announced as an event."""

from __future__ import annotations

import contextlib
import heapq
import logging
import threading
import time
from collections.abc import Iterator, Mapping
from typing import Any, Literal

import zenoh

from orthosis.wire import keys
from orthosis.wire.keys import Modality
from orthosis.wire.messages import (
    Cue,
    EmgSample,
    Event,
    JointAngleSample,
    LabelSample,
    MotorCommandMessage,
    MotorPositionSample,
    Override,
    PressureSample,
    SensorMessage,
)
from orthosis_services.bus import (
    AnySequence,
    Delivery,
    EventPublisher,
    Inbox,
    Presence,
    PresenceTimeoutError,
    RejectionReporter,
    ServiceError,
    TypedPublisher,
    wait_for_presence,
    wait_until_reachable,
)
from orthosis_services.bus.stream_publisher import BatchSink, StreamPublisher
from orthosis_services.bus.systemd_notify import LIVENESS
from orthosis_services.gateway.pacing import (
    AsapPacer,
    LockstepGate,
    RealtimePacer,
    completed_tick,
)
from orthosis_services.gateway.round_flush import EachDeviceFlush, RoundFlush, TickFlush
from orthosis_services.gateway.settings import GatewaySettings
from orthosis_services.gateway.simulated_source import CueFollowingSource
from orthosis_services.gateway.sources import (
    ButtonReading,
    DeviceReading,
    EmgReading,
    ScalarReading,
    SensorSource,
    Severity,
)

logger = logging.getLogger(__name__)

SERVICE = "gateway"
# While the sources run in threads of their own, or are done and the gateway lingers, the
# main thread wakes this often (to see them end, and to beat the liveness systemd watches).
_SUPERVISE_S = 0.1
Outcome = Literal["running", "finished", "stopped", "failed"]


class _Report:
    """A source's ``SourceReport``: problems become counted, rate-limited rejections of the
    source's topic, notices become info events."""

    def __init__(self, device: str, reporter: RejectionReporter, publish: EventPublisher) -> None:
        self._device, self._reporter, self._publish = device, reporter, publish

    def problem(self, reason: str, text: str, *, count: int = 1) -> None:
        self._reporter.reject(self._device, "source", reason, text, count=count)

    def notice(self, kind: str, text: str, *, severity: Severity = "info") -> None:
        level = {"info": logging.INFO, "warning": logging.WARNING}.get(severity, logging.ERROR)
        logger.log(level, "%s: %s: %s", self._device, kind, text)
        self._publish(_event(self._device, kind, severity, text))


def _event(device: str, kind: str, severity: Severity, text: str, **details: Any) -> Event:
    return Event(
        device=device, service=SERVICE, kind=kind, severity=severity, text=text,
        wall_time_ns=time.time_ns(), details=details,
    )  # fmt: skip


class SensorFeed:
    """Publishes one device's source; ``run`` is the body of the device's thread."""

    _SCALAR_SCHEMAS: Mapping[Modality, type[SensorMessage]] = {
        Modality.MOTOR: MotorPositionSample,
        Modality.IMU: JointAngleSample,
        Modality.PRESSURE: PressureSample,
    }

    def __init__(
        self,
        session: zenoh.Session,
        device: str,
        source: SensorSource,
        settings: GatewaySettings,
        batches: BatchSink,
        round_flush: TickFlush,
    ) -> None:
        self.device = device
        self.source = source
        self.settings = settings
        self.outcome: Outcome = "running"
        self.counts: dict[str, int] = {}
        self._publish_event = EventPublisher(session)
        self.reporter = RejectionReporter(
            SERVICE, self._publish_event, min_interval_s=settings.event_interval_s
        )
        self.report = _Report(device, self.reporter, self._publish_event)
        self._round = round_flush
        self._last_time_ns: int | None = None
        self._last_tick: int | None = None
        self._emg = StreamPublisher(session, batches, keys.sensor(device, Modality.EMG), EmgSample)
        self._scalars: dict[Modality, StreamPublisher[Any]] = {
            modality: StreamPublisher(session, batches, keys.sensor(device, modality), schema)
            for modality, schema in self._SCALAR_SCHEMAS.items()
        }
        self._labels = StreamPublisher(session, batches, keys.label(device), LabelSample)
        # The device's emergency button: rare, and it must arrive (docs/serial-protocol.md).
        self._button = TypedPublisher(session, keys.override(device), Override, Delivery.COMMAND)
        self._inbox: Inbox | None = None
        self._gate: LockstepGate | None = None
        self._cue_inbox: Inbox | None = None
        if isinstance(source, CueFollowingSource):
            # Cues are rare and must reach the subject: handled in this device's thread.
            self._cue_inbox = Inbox(session, self.reporter, sequence=AnySequence())
            follow = source.follow_cue
            self._cue_inbox.subscribe(
                keys.cue(device), Cue, lambda received: follow(received.message)
            )
        if settings.pacing == "lockstep" and not source.live:
            self._inbox = Inbox(session, self.reporter, sequence=AnySequence())
            self._gate = LockstepGate(
                self._inbox.dispatch,
                settings.lockstep_timeout_s,
                window=settings.lockstep_window,
            )
            gate = self._gate
            self._inbox.subscribe(
                keys.motor_command(device),
                MotorCommandMessage,
                lambda received: gate.seen(received.message.seq),
            )
        self._pacer = (
            RealtimePacer(settings.speed)
            if settings.pacing == "realtime" and not source.live
            else AsapPacer()
        )

    def close(self) -> None:
        if self._inbox is not None:
            self._inbox.close()
        if self._cue_inbox is not None:
            self._cue_inbox.close()
        self._emg.close()
        self._labels.close()
        self._button.close()
        for publisher in self._scalars.values():
            publisher.close()

    def run(self, stop: threading.Event) -> None:
        """The body of the device's own thread: its source, paced by its own pacer."""
        try:
            self.begin()
            for reading in self.source.readings(stop, self.report):
                if not self._pacer.wait_until_due(reading.sensor_time_ns, stop):
                    self.outcome = "stopped"
                    break
                self.outcome = self.take(reading, stop)
                if self.outcome != "running":
                    break
            else:
                self.outcome = self.end(stop)
        except Exception as error:
            self.fail(error)
        self.finish()

    def finish(self) -> None:
        """Nothing more comes from this device."""
        self._round.finished(self.device)
        self.reporter.flush()

    def begin(self) -> None:
        logger.info("%s: streaming %s", self.device, self.source.description)
        self._last_time_ns = None
        self._last_tick = None

    def take(self, reading: DeviceReading, stop: threading.Event) -> Outcome:
        """Publish one reading that is due; "running" unless the lockstep replay ended."""
        self._publish(reading)
        self._round.reading_done(self.device)
        self._last_time_ns = reading.sensor_time_ns
        if not isinstance(reading, EmgReading):
            return "running"
        tick = completed_tick(reading.sensor_time_ns)
        if tick != self._last_tick:
            # This frame completes a tick: what the device sent for it may go. (A frame
            # within the tick waits for the next: the features need it only then.)
            self._round.tick_done(self.device)
            self._last_tick = tick
        if self._cue_inbox is not None:
            self._cue_inbox.dispatch(0.0)
        self.reporter.flush()
        if self._gate is not None and self._gate.needs_wait(reading.sensor_time_ns):
            return self._lockstep(self._gate.awaited_tick(reading.sensor_time_ns), stop)
        return "running"

    def end(self, stop: threading.Event) -> Outcome:
        """The source has no more readings."""
        if stop.is_set():
            return "stopped"
        text = f"{self.source.description} finished after {sum(self.counts.values())} samples"
        logger.info("%s: %s", self.device, text)
        self._publish_event(
            _event(self.device, "source_finished", "info", text, samples=dict(self.counts),
                   last_sensor_time_ns=self._last_time_ns)
        )  # fmt: skip
        return "finished"

    def fail(self, error: Exception) -> None:
        # A source that breaks (a port unplugged mid-read) stops this device only.
        logger.exception("%s: source %s failed", self.device, self.source.description)
        self._publish_event(
            _event(self.device, "source_failed", "error", f"{self.source.description}: {error}")
        )
        self.outcome = "failed"

    def _lockstep(self, tick: int, stop: threading.Event) -> Outcome:
        assert self._gate is not None
        arrived = self._gate.wait_for(tick, stop)
        if arrived is None:
            return "stopped"
        if not arrived:
            text = (
                f"no motor command with seq >= {tick} within {self._gate.timeout_s:g} s: "
                "stopping the lockstep replay (is the pipeline running, and does the model "
                "get every modality it needs?)"
            )
            logger.error("%s: %s", self.device, text)
            self._publish_event(
                _event(self.device, "lockstep_timeout", "error", text, tick=tick,
                       timeout_s=self._gate.timeout_s)
            )  # fmt: skip
            return "failed"
        return "running"

    def _publish(self, reading: DeviceReading) -> None:
        device, time_ns = self.device, reading.sensor_time_ns
        if isinstance(reading, EmgReading):
            seq = self._next_seq("emg")
            self._emg.put(
                EmgSample(device=device, seq=seq, sensor_time_ns=time_ns, kind=reading.kind,
                          emg=list(reading.emg))
            )  # fmt: skip
        elif isinstance(reading, ScalarReading):
            seq = self._next_seq(reading.modality.value)
            self._scalars[reading.modality].put(_scalar_message(device, seq, reading))
        elif isinstance(reading, ButtonReading):
            seq = self._next_seq("override")
            self._button.put(
                Override(device=device, seq=seq, pressed=reading.pressed,
                         wall_time_ns=time.time_ns())
            )  # fmt: skip
        else:
            seq = self._next_seq("label")
            self._labels.put(
                LabelSample(device=device, seq=seq, sensor_time_ns=time_ns, intent=reading.intent)
            )

    def _next_seq(self, topic: str) -> int:
        seq = self.counts.get(topic, 0)
        self.counts[topic] = seq + 1
        return seq


def _scalar_message(device: str, seq: int, reading: ScalarReading) -> SensorMessage:
    common: dict[str, Any] = {
        "device": device,
        "seq": seq,
        "sensor_time_ns": reading.sensor_time_ns,
    }
    if reading.modality == Modality.MOTOR:
        return MotorPositionSample(**common, motor_position_counts=reading.value)
    if reading.modality == Modality.IMU:
        return JointAngleSample(**common, joint_angle_rad=reading.value)
    return PressureSample(**common, pressure_n=reading.value)


def stream_in_step(feeds: list[SensorFeed], pacer: RealtimePacer, stop: threading.Event) -> None:
    """Every feed's readings in one thread, merged in sensor-time order and paced by one
    pacer: devices whose sources start together stay in step, tick for tick. A source that
    ends or fails ends its own device only."""

    def readings(index: int, feed: SensorFeed) -> Iterator[tuple[int, int, int, DeviceReading]]:
        try:
            feed.begin()
            for number, reading in enumerate(feed.source.readings(stop, feed.report)):
                yield reading.sensor_time_ns, index, number, reading
            if feed.outcome == "running":
                feed.outcome = feed.end(stop)
        except Exception as error:
            feed.fail(error)
        feed.finish()

    for _time_ns, index, _number, reading in heapq.merge(
        *(readings(index, feed) for index, feed in enumerate(feeds))
    ):
        LIVENESS.beat()  # the thread that publishes every device's readings turned
        feed = feeds[index]
        if feed.outcome != "running":
            continue
        if not pacer.wait_until_due(reading.sensor_time_ns, stop):
            break
        feed.outcome = feed.take(reading, stop)
    for feed in feeds:
        if feed.outcome == "running":
            feed.outcome = "stopped"
            feed.finish()


class Gateway:
    """The service. Receives an open session and one source per device."""

    def __init__(
        self,
        session: zenoh.Session,
        settings: GatewaySettings,
        sources: Mapping[str, SensorSource],
    ) -> None:
        missing = [device for device in settings.devices if device not in sources]
        if missing:
            raise ServiceError(f"no source for devices {missing}")
        self._session = session
        self._settings = settings
        self._sources = sources

    def serve(self, stop: threading.Event) -> None:
        settings = self._settings
        with contextlib.ExitStack() as stack:
            # One sink for every device. Recordings and simulated subjects paced in real time
            # run in step, in one thread: one batch and one wake-up per tick for all of them.
            batches = BatchSink(self._session, SERVICE)
            stack.callback(batches.close)
            sources = [self._sources[device] for device in settings.devices]
            live = any(s.live for s in sources)
            in_step = settings.pacing == "realtime" and not live
            round_flush: TickFlush = (
                RoundFlush(batches, settings.devices)
                if in_step
                else EachDeviceFlush(batches, every_reading=live)
            )
            streamers = []
            for device, source in zip(settings.devices, sources, strict=True):
                streamer = SensorFeed(self._session, device, source, settings, batches, round_flush)
                stack.callback(streamer.close)
                streamers.append(streamer)
            stack.enter_context(Presence(self._session, SERVICE, settings.devices))
            LIVENESS.serving()
            logger.info("%s ready for devices %s", SERVICE, ", ".join(settings.devices))
            if not self._await_services(stop):
                return
            if in_step:
                stream_in_step(streamers, RealtimePacer(settings.speed), stop)
            else:
                threads = [
                    threading.Thread(target=s.run, args=(stop,), name=f"gateway {s.device}")
                    for s in streamers
                ]
                for thread in threads:
                    thread.start()
                for thread in threads:  # each one returns soon after ``stop`` is set
                    while thread.is_alive():
                        thread.join(_SUPERVISE_S)
                        # Proves this thread only: a source may rightly block on a silent port.
                        LIVENESS.beat()
            failed = [s.device for s in streamers if s.outcome == "failed"]
            if settings.linger and not stop.is_set():
                logger.info("sources ended; lingering until stopped")
                while not stop.wait(_SUPERVISE_S):
                    LIVENESS.beat()
        if failed:
            raise ServiceError(f"streaming failed for devices {', '.join(failed)}")

    def _await_services(self, stop: threading.Event) -> bool:
        """Wait (until stopped) for the ``--wait-for`` services of every device."""
        wanted = [keys.alive(d, s) for d in self._settings.devices for s in self._settings.wait_for]
        if not wanted:
            return True
        logger.info("waiting for %s", ", ".join(wanted))
        # Present first (the router knows), then reachable: a reading sent before this
        # process and the service have linked would reach nobody (``presence``).
        for wait in (wait_for_presence, wait_until_reachable):
            warned = False
            while not stop.is_set():
                LIVENESS.beat()
                try:
                    wait(self._session, wanted, 1.0)
                    break
                except PresenceTimeoutError as error:
                    if wait is wait_until_reachable and not warned:
                        logger.warning("%s; still asking", error)
                        warned = True
        return not stop.is_set()
