"""The device emulator service: every device's ``EmulatedDevice`` ticked at 100 Hz of
wall time, in one thread, with the bus for what only a simulation has.

On the bus it only *listens* to the calibration cues (the simulated subject hears the
therapist) and to ``keys.simulation_button`` (a hand pressing the emulated button), and
publishes ``keys.simulation_truth`` (what the subject really intends, for monitors and the
recorder). Everything the pipeline uses travels over the serial line, as with hardware.

SIGUSR1 unplugs every device's cable (the port's link disappears, hosts see a hang-up),
SIGUSR2 plugs them back in: the fault a host must survive, on demand.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections.abc import Iterator
from types import FrameType

import zenoh

from orthosis.algorithm.algorithm_config import TICK_PERIOD_NS
from orthosis.wire import keys
from orthosis.wire.messages import Cue, LabelSample, Override
from orthosis_services.bus import (
    AnySequence,
    BatchSink,
    EventPublisher,
    Inbox,
    Presence,
    Received,
    RejectionReporter,
    StreamPublisher,
)
from orthosis_services.device_emulator.emulated_device import EmulatedDevice
from orthosis_services.device_emulator.settings import EmulatorSettings
from orthosis_services.gateway.sources import Severity

logger = logging.getLogger(__name__)

SERVICE = "device_emulator"
MAX_CATCH_UP_TICKS = 50  # after a stall, at most this many ticks at once (then the rest later)


class _LogReport:
    """The simulated subject's notices (cues taken up, a calibration ended): logged."""

    def __init__(self, device: str) -> None:
        self._device = device

    def problem(self, reason: str, text: str, *, count: int = 1) -> None:
        logger.warning("%s: %s: %s", self._device, reason, text)

    def notice(self, kind: str, text: str, *, severity: Severity = "info") -> None:
        logger.info("%s: %s: %s", self._device, kind, text)


class DeviceEmulator:
    """The service. Receives an open session; ``serve`` runs until ``stop`` is set."""

    def __init__(self, session: zenoh.Session, settings: EmulatorSettings) -> None:
        self._session = session
        self._settings = settings
        self._cable: str | None = None  # "unplug" / "plug", set by the signal handlers
        self._devices: list[EmulatedDevice] = []

    def serve(self, stop: threading.Event) -> None:
        settings = self._settings
        settings.port_dir.mkdir(parents=True, exist_ok=True)
        timeout_us = round(settings.heartbeat_timeout_ms * 1e3)
        publish_event = EventPublisher(self._session)
        reporter = RejectionReporter(
            SERVICE, publish_event, min_interval_s=settings.event_interval_s
        )
        with contextlib.ExitStack() as stack:
            devices = []
            for index, device in enumerate(settings.devices):
                emulated = EmulatedDevice(
                    device, settings.seed + index, settings.port_of(device),
                    emg_kind=settings.emg_kind, heartbeat_timeout_us=timeout_us,
                )  # fmt: skip
                stack.callback(emulated.close)
                devices.append(emulated)
                logger.info("%s: serial port at %s", device, emulated.port.link)
            self._devices = devices
            inbox = Inbox(self._session, reporter, sequence=AnySequence())
            stack.callback(inbox.close)
            batches = BatchSink(self._session, SERVICE)
            stack.callback(batches.close)
            truths = []
            for emulated in devices:
                self._listen(inbox, emulated)
                truth = StreamPublisher(
                    self._session, batches, keys.simulation_truth(emulated.device), LabelSample
                )
                stack.callback(truth.close)
                truths.append(truth)
            stack.enter_context(self._cable_signals())
            stack.enter_context(Presence(self._session, SERVICE, settings.devices))
            logger.info("%s ready for devices %s", SERVICE, ", ".join(settings.devices))
            self._run(stop, inbox, devices, truths, batches, reporter)

    def _listen(self, inbox: Inbox, emulated: EmulatedDevice) -> None:
        def press(received: Received[Override]) -> None:
            emulated.firmware.button_pressed = received.message.pressed
            state = "pressed" if received.message.pressed else "released"
            logger.info("%s: emergency button %s", emulated.device, state)

        def cue(received: Received[Cue]) -> None:
            emulated.subject.follow_cue(received.message)

        inbox.subscribe(keys.simulation_button(emulated.device), Override, press)
        inbox.subscribe(keys.cue(emulated.device), Cue, cue)

    def _run(
        self,
        stop: threading.Event,
        inbox: Inbox,
        devices: list[EmulatedDevice],
        truths: list[StreamPublisher[LabelSample]],
        batches: BatchSink,
        reporter: RejectionReporter,
    ) -> None:
        reports = [_LogReport(emulated.device) for emulated in devices]
        start_ns = time.monotonic_ns()
        tick = 0
        while not stop.is_set():
            due_ns = start_ns + tick * TICK_PERIOD_NS
            inbox.dispatch(max(due_ns - time.monotonic_ns(), 0) / 1e9)
            self._apply_cable()
            for _ in range(MAX_CATCH_UP_TICKS):
                if time.monotonic_ns() < start_ns + tick * TICK_PERIOD_NS:
                    break
                for emulated, truth, report in zip(devices, truths, reports, strict=True):
                    told = emulated.tick(report)
                    truth.put(
                        LabelSample(
                            device=emulated.device, seq=tick,
                            sensor_time_ns=told.sensor_time_ns, intent=told.intent,
                        )
                    )  # fmt: skip
                    emulated.port.flush()
                tick += 1
                batches.flush()
            reporter.flush()

    def _apply_cable(self) -> None:
        action, self._cable = self._cable, None
        if action is None:
            return
        for emulated in self._devices:
            if action == "unplug":
                emulated.unplug()
            else:
                emulated.replug()
            logger.warning("%s: cable %sged", emulated.device, action)

    @contextlib.contextmanager
    def _cable_signals(self) -> Iterator[None]:
        def handle(signum: int, _frame: FrameType | None) -> None:
            self._cable = "unplug" if signum == signal.SIGUSR1 else "plug"

        previous = {sig: signal.signal(sig, handle) for sig in (signal.SIGUSR1, signal.SIGUSR2)}
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
