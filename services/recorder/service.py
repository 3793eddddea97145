"""The recorder: everything of its devices off the bus and into MCAP files, never slowing
anyone down.

The subscriptions (``RecorderSettings.subscriptions``: the services' batches of every stream
and each device's other topics, or the ``key_expressions`` filter) only timestamp a sample
in Zenoh's callback (``log_time`` = wall-clock receive time) and put it into a bounded queue
without ever waiting — when the queue is full the sample is dropped and counted, so a slow
disk costs the recording samples, never the control path its time. A writer thread of its
own validates each payload against its topic's schema (unknown topics, malformed payloads
and foreign devices are rejected, counted and reported, not written) and appends the wire
bytes; a batch is split into its messages, each written on its device's channel as if it had
arrived alone (messages of devices not recorded are skipped). On stop the subscribers go
first, the queue is drained, and the file is finished (several files with rotation: see
``rotation``). A disk that refuses writes (full) costs the messages it refused, each counted
and reported like a queue-full drop (reason ``recorder_disk_full``), never the recorder: it
says so (``recording_suspended``) and starts a new file once there is room
(``recording_resumed``). Every message received is written, rejected or dropped and counted.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from orthosis.errors import InvalidInputError
from orthosis.wire import keys
from orthosis.wire.messages import Event, decode
from orthosis.wire.tick_batches import decode_batch
from orthosis.wire.topic_schemas import schema_of_topic
from orthosis_services.bus import EventPublisher, Presence, RejectionReporter, topic_of
from orthosis_services.bus.entities import undeclare_quietly
from orthosis_services.bus.notice import Notice
from orthosis_services.bus.rejections import invalid_reason
from orthosis_services.bus.systemd_notify import LIVENESS
from orthosis_services.recorder.recording_file import LIBRARY, RecorderError
from orthosis_services.recorder.rotation import RotatingRecording
from orthosis_services.recorder.settings import RecorderSettings

logger = logging.getLogger(__name__)

SERVICE = "recorder"
_BATCHES = f"{keys.ROOT}/{keys.BATCH_CHUNK}/"
_DESCRIBED_SETTINGS = {
    "chunk_size_bytes", "flush_interval_s", "compression", "rotate_size_bytes",
    "rotate_duration_s", "queue_capacity", "key_expressions",
}  # fmt: skip
_STOP_POLL_S = 0.2
# The writer wakes at least this often, idle or not, and beats the liveness systemd watches.
_WRITER_BEAT_S = 0.5
# A full queue of 16 k samples takes well under a second to write; a minute means a hung disk.
_WRITER_JOIN_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class _Sample:
    key: str
    payload: bytes
    log_time_ns: int


class _DropCounter:
    """Samples the subscriptions could not queue, per key; taken (and reset) by the writer."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: dict[str, int] = {}
        self.total = 0

    def add(self, key: str) -> None:
        with self._lock:
            self._pending[key] = self._pending.get(key, 0) + 1
            self.total += 1

    def take(self) -> dict[str, int]:
        with self._lock:
            pending, self._pending = self._pending, {}
            return pending


class _Writer(threading.Thread):
    """Owns the recording file: validates, writes, flushes on time, reports drops."""

    def __init__(
        self,
        recording: RotatingRecording,
        inbound: queue.Queue[_Sample | None],
        drops: _DropCounter,
        reporter: RejectionReporter,
        settings: RecorderSettings,
        announce: Callable[[Notice], None],
    ) -> None:
        super().__init__(name="recorder writer", daemon=True)
        self.error: BaseException | None = None
        self.missing_by_seq = 0
        self._recording = recording
        self._inbound = inbound
        self._drops = drops
        self._reporter = reporter
        self._settings = settings
        self._announce = announce
        self._devices = frozenset(settings.devices)
        self._last_seq: dict[str, int] = {}

    def run(self) -> None:
        interval_s = self._settings.flush_interval_s
        next_flush = time.monotonic() + interval_s
        try:
            while True:
                try:
                    timeout_s = min(next_flush - time.monotonic(), _WRITER_BEAT_S)
                    sample = self._inbound.get(timeout=max(timeout_s, 0.0))
                except queue.Empty:
                    pass
                else:
                    if sample is None:  # the stop sentinel: everything before it is written
                        break
                    self._record(sample)
                if (now := time.monotonic()) >= next_flush:
                    self._housekeeping()
                    next_flush = now + interval_s
                LIVENESS.beat()  # the thread that writes every sample turned
            self._housekeeping()
        except Exception as error:  # handed to the main thread, which turns it into exit code 1
            logger.exception("recorder writer failed")
            self.error = error

    def _housekeeping(self) -> None:
        self._recording.flush()
        for notice in self._recording.take_notices():
            self._announce(notice)
        for key, count in self._recording.take_drops().items():
            self._reject(
                key,
                "recorder_disk_full",
                f"{count} message(s) dropped: the disk refused them (see recording_suspended)",
                count=count,
            )
        for key, count in self._drops.take().items():
            self._reject(
                key,
                "recorder_queue_full",
                f"{count} sample(s) dropped: the recorder is not keeping up",
                count=count,
            )
        self._reporter.flush()

    def _record(self, sample: _Sample) -> None:
        if sample.key.startswith(_BATCHES):
            self._record_batch(sample)
        else:
            self._record_one(sample.key, sample.payload, sample.log_time_ns)

    def _record_batch(self, sample: _Sample) -> None:
        try:
            items = decode_batch(sample.payload)
        except InvalidInputError as error:
            self._reject(sample.key, "malformed_batch", str(error))
            return
        for item in items:
            if item.device in self._devices:
                key = f"{keys.ROOT}/{item.device}/{item.topic}"
                self._record_one(key, item.payload, sample.log_time_ns)

    def _record_one(self, key: str, payload: bytes, log_time_ns: int) -> None:
        schema = schema_of_topic(topic_of(key))
        if schema is None:
            self._reject(key, "unknown_topic", f"no schema is known for key {key!r}")
            return
        if len(payload) > self._settings.max_payload_bytes:
            self._reject(
                key, "too_large",
                f"payload of {len(payload)} bytes exceeds {self._settings.max_payload_bytes}",
            )  # fmt: skip
            return
        try:
            message = decode(schema, payload)
        except InvalidInputError as error:
            self._reject(key, invalid_reason(schema, payload), str(error))
            return
        if message.device != _device_of(key):
            self._reject(
                key, "unknown_device", f"message for device {message.device!r} arrived on {key!r}"
            )
            return
        sensor_time_ns: int | None = getattr(message, "sensor_time_ns", None)
        seq: int | None = getattr(message, "seq", None)
        if seq is not None:
            self._count_gap(key, seq)
        self._recording.write(
            key,
            schema,
            message,
            payload,
            log_time_ns=log_time_ns,
            # Sensor time where the message has one (config and override have none).
            publish_time_ns=log_time_ns if sensor_time_ns is None else sensor_time_ns,
            sequence=seq,
        )

    def _count_gap(self, key: str, seq: int) -> None:
        """Samples lost before they reached us (Zenoh DROP upstream) show as sequence gaps; a
        restarted source numbering from 0 again is a restart, not a gap."""
        last = self._last_seq.get(key)
        if last is not None and seq > last + 1:
            self.missing_by_seq += seq - last - 1
        self._last_seq[key] = seq

    def _reject(self, key: str, reason: str, text: str, *, count: int = 1) -> None:
        self._reporter.reject(_device_of(key), topic_of(key), reason, text, count=count)


def _device_of(key: str) -> str | None:
    try:
        return keys.device_of(key)
    except InvalidInputError:
        return None


class Recorder:
    """The service. Receives an open session; ``serve`` runs until ``stop`` is set."""

    def __init__(
        self,
        session: zenoh.Session,
        settings: RecorderSettings,
        *,
        wall_clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self._session = session
        self._settings = settings
        self._wall_clock_ns = wall_clock_ns
        self.path: str | None = None

    def serve(self, stop: threading.Event) -> None:
        settings = self._settings
        started_ns = self._wall_clock_ns()
        recording = RotatingRecording(
            settings,
            {
                "devices": ",".join(settings.devices),
                "key_expressions": ",".join(settings.subscriptions()),
                "software": LIBRARY,
                "host": socket.gethostname(),
                "started_wall_time_ns": str(started_ns),
                # How the file was written: chunking (the loss window), compression, rotation.
                "recorder_settings": settings.model_dump_json(include=_DESCRIBED_SETTINGS),
            },
            devices=settings.devices,
            wall_clock_ns=self._wall_clock_ns,
        )
        path = recording.path
        self.path = str(path)
        publish_event = EventPublisher(self._session)
        reporter = RejectionReporter(
            SERVICE, publish_event, min_interval_s=settings.event_interval_s
        )
        inbound: queue.Queue[_Sample | None] = queue.Queue(settings.queue_capacity)
        drops = _DropCounter()
        writer = _Writer(
            recording, inbound, drops, reporter, settings, self._notice_announcer(publish_event)
        )
        writer.start()
        try:
            with contextlib.ExitStack() as stack:
                for key_expression in settings.subscriptions():
                    subscriber = self._subscribe(key_expression, inbound, drops)
                    stack.callback(undeclare_quietly, subscriber)
                stack.enter_context(Presence(self._session, SERVICE, settings.devices))
                LIVENESS.serving()
                logger.info("recording %s to %s", ", ".join(settings.devices), path)
                self._announce(publish_event, "recording_started", f"recording to {path}", {})
                while writer.is_alive() and not stop.wait(_STOP_POLL_S):
                    pass
        finally:
            # The subscribers are gone: nothing arrives after the sentinel, and everything
            # before it is written before the file is finished.
            _stop_writer(inbound, writer)
            stats = self._close(recording, writer, reporter, drops)
        if writer.error is not None:
            raise RecorderError(f"writing {path} failed: {writer.error}") from writer.error
        self.path = str(recording.path)
        self._announce(publish_event, "recording_finished", f"finished {path}", stats)

    def _close(
        self,
        recording: RotatingRecording,
        writer: _Writer,
        reporter: RejectionReporter,
        drops: _DropCounter,
    ) -> dict[str, int]:
        """Finish the file with its statistics, or only close it if the writer failed."""
        stats = {
            "messages_written": recording.messages_written,
            "channels": len(recording.message_counts),
            "files": len(recording.paths),
            "dropped_queue_full": drops.total,
            "rejected": reporter.counter.total(),
            "missing_by_seq": writer.missing_by_seq,
            "dropped_disk_full": recording.dropped_disk_full,
        }
        if writer.error is not None or writer.is_alive():
            recording.abandon()
            logger.error(
                "%s left unfinished: salvage it with orthosis recording repair", recording.path
            )
            return stats
        metadata = {name: str(value) for name, value in stats.items()}
        metadata["finished_wall_time_ns"] = str(self._wall_clock_ns())
        recording.finish(metadata)
        logger.info(
            "finished %s: %d messages on %d channels in %d file(s); %d dropped, %d rejected, "
            "%d missing by seq, %d refused by the disk",
            recording.path, *stats.values(),
        )  # fmt: skip
        return stats

    def _subscribe(
        self, key_expression: str, inbound: queue.Queue[_Sample | None], drops: _DropCounter
    ) -> zenoh.Subscriber[None]:
        clock = self._wall_clock_ns

        def enqueue(sample: zenoh.Sample) -> None:
            # Runs on a Zenoh thread: stamp and queue, never wait (a wait would stall Zenoh's
            # reception of every key; a full queue drops and counts instead).
            if sample.kind != zenoh.SampleKind.PUT:
                return
            key = str(sample.key_expr)
            try:
                inbound.put_nowait(_Sample(key, sample.payload.to_bytes(), clock()))
            except queue.Full:
                drops.add(key)

        return self._session.declare_subscriber(key_expression, enqueue)

    def _notice_announcer(self, publish_event: Callable[[Event], None]) -> Callable[[Notice], None]:
        """Log a notice of the recording and publish it as an event of every device."""

        def announce(notice: Notice) -> None:
            log = logger.info if notice.severity == "info" else logger.error
            log("%s: %s", notice.kind, notice.text)
            for device in self._settings.devices:
                publish_event(
                    Event(
                        device=device,
                        service=SERVICE,
                        kind=notice.kind,
                        severity=notice.severity,
                        text=notice.text,
                        wall_time_ns=self._wall_clock_ns(),
                        details=dict(notice.details),
                    )
                )

        return announce

    def _announce(
        self,
        publish_event: Callable[[Event], None],
        kind: str,
        text: str,
        counts: dict[str, int],
    ) -> None:
        for device in self._settings.devices:
            publish_event(
                Event(
                    device=device,
                    service=SERVICE,
                    kind=kind,
                    severity="info",
                    text=text,
                    wall_time_ns=self._wall_clock_ns(),
                    details={"path": self.path, **counts},
                )
            )


def _stop_writer(inbound: queue.Queue[_Sample | None], writer: _Writer) -> None:
    """Queue the stop sentinel (waiting for room only while the writer can make some), then
    wait for the writer to write everything before it."""
    while writer.is_alive():
        try:
            inbound.put(None, timeout=0.5)
            break
        except queue.Full:
            continue
    writer.join(_WRITER_JOIN_TIMEOUT_S)
