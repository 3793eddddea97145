"""The device path with real processes: the device emulator on a pty, the gateway reading its
serial line, the motor bridge writing to it. The motor follows the bridge, not the script;
the device's button wins; a dead bridge leaves the motor to the firmware's timeout; an
unplugged port is reported and reconnected; malformed downlink lines move nothing."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import serial
import zenoh

from orthosis.intents import Intent
from orthosis.wire import keys
from orthosis.wire.keys import Modality
from orthosis.wire.messages import (
    Cue,
    Event,
    LabelSample,
    MotorPositionSample,
    Override,
)
from orthosis_services.serial_link.frames import encode_frame
from tests.integration.conftest import Collect, Collector, ServiceProcess, StartService
from tests.integration.motor_bridge_harness import EXTEND, RETRACT, Bridge, put
from tests.message_builders import feature_tick, intent_message

DEVICE = "d1"
# Encoder counts of the emulated motor: extended near 0, retracted above 5,000.
NEAR_EXTENDED, NEAR_RETRACTED = 500.0, 4_500.0


class IntentFeed:
    """Fresh intents at 50 Hz from a thread, of the intent set last, each after a feature tick
    of its sensor time (as the standardiser and inference would send them: a bridge on a real
    motor refuses an intent before the device's first feature tick); stops when ``close`` is
    called."""

    def __init__(self, session: zenoh.Session, intent: Intent) -> None:
        self.intent = intent
        self._session = session
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq, start = 0, time.monotonic()
        while not self._stop.wait(0.02):
            seq += 1
            sensor_time_ns = round((time.monotonic() - start) * 1e9)
            features = feature_tick(seq, sensor_time_ns, device=DEVICE)
            put(self._session, keys.features(DEVICE), features)
            put(
                self._session,
                keys.intent(DEVICE),
                intent_message(seq, self.intent, device=DEVICE, sensor_time_ns=sensor_time_ns),
            )

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


@contextmanager
def intent_feed(session: zenoh.Session, intent: Intent) -> Iterator[IntentFeed]:
    feed = IntentFeed(session, intent)
    try:
        yield feed
    finally:
        feed.close()


@dataclass(frozen=True)
class DevicePath:
    """The emulated device on its port, the gateway reading it and (maybe) the bridge."""

    port: Path
    device: ServiceProcess
    bridge: ServiceProcess | None


def start_device_path(
    start_service: StartService, tmp_path: Path, *, with_bridge: bool
) -> DevicePath:
    port_dir = tmp_path / "ports"
    port = port_dir / f"{DEVICE}.tty"
    device = start_service(
        "device_emulator", "device_emulator", [DEVICE], "--device", DEVICE,
        "--port-dir", str(port_dir), "--seed", "3",
    )  # fmt: skip
    start_service(
        "gateway", "gateway", [DEVICE], "--device", DEVICE, "--source", "serial",
        "--port", str(port),
    )  # fmt: skip
    bridge = None
    if with_bridge:
        bridge = start_service(
            "motor_bridge", "motor_bridge", [DEVICE], "--device", DEVICE,
            "--model-version", "1", "--no-query-model", "--motor", "serial", "--port", str(port),
        )  # fmt: skip
    return DevicePath(port, device, bridge)


def encoder_reaches(
    encoder: Collector[MotorPositionSample], above: float | None = None, below: float | None = None
) -> MotorPositionSample:
    def done(sample: MotorPositionSample) -> bool:
        position = sample.motor_position_counts
        return (above is None or position > above) and (below is None or position < below)

    return encoder.expect(done, what=f"the encoder above {above} / below {below}", timeout_s=10)


def still_positions(encoder: Collector[MotorPositionSample], seconds: float) -> list[float]:
    """The encoder positions of the next ``seconds`` (after dropping what came before)."""
    encoder.drain()
    time.sleep(seconds)
    return [sample.motor_position_counts for sample in encoder.drain()]


def expect_events(events: Collector[Event], *kinds: str) -> dict[str, Event]:
    """The first event of each kind from now on, in whatever order they come: the gateway
    and the motor bridge notice the same cable independently."""
    found: dict[str, Event] = {}
    while len(found) < len(kinds):
        missing = tuple(kind for kind in kinds if kind not in found)

        def wanted(event: Event, missing: tuple[str, ...] = missing) -> bool:
            return event.kind in missing

        event = events.expect(wanted, what=f"{' and '.join(missing)} event", timeout_s=10)
        found[event.kind] = event
    return found


def test_the_motor_follows_the_bridge_and_the_button_wins(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    encoder = collect(keys.sensor(DEVICE, Modality.MOTOR), MotorPositionSample)
    truth = collect(keys.simulation_truth(DEVICE), LabelSample)
    bridge = Bridge(collect, DEVICE)
    start_device_path(start_service, tmp_path, with_bridge=True)
    encoder_reaches(encoder, below=NEAR_EXTENDED)  # powered up, tendon extended
    # The subject is told to close (and does, by the truth topic); the classifier says open:
    # the motor goes where the bridge sends it.
    cue = Cue(
        device=DEVICE, calibration_id="test", seq=0, protocol="test", step=0, steps=1,
        condition=1, text="close your hand", instruction=Intent.CLOSE, label=Intent.CLOSE,
        duration_ns=60_000_000_000, sensor_time_ns=0, wall_time_ns=time.time_ns(),
    )  # fmt: skip
    put(session, keys.cue(DEVICE), cue)
    truth.expect(lambda m: m.intent == Intent.CLOSE, what="the subject intending to close")
    with intent_feed(session, Intent.OPEN) as feed:
        bridge.commands.expect(lambda m: m.command == RETRACT, what="a retract command")
        encoder_reaches(encoder, above=NEAR_RETRACTED)
        feed.intent = Intent.CLOSE
        bridge.commands.expect(lambda m: m.command == EXTEND, what="an extend command")
        encoder_reaches(encoder, below=NEAR_EXTENDED)
        # The device's button, pressed while the subject intends to close and the classifier
        # says close: the tendon retracts (the hand opens), by the firmware and the bridge.
        press = Override(device=DEVICE, seq=1, pressed=True, wall_time_ns=time.time_ns())
        put(session, keys.simulation_button(DEVICE), press)
        bridge.commands.expect(
            lambda m: m.source == "override" and m.command == RETRACT, what="the override"
        )
        encoder_reaches(encoder, above=NEAR_RETRACTED)
        assert truth.drain()[-1].intent == Intent.CLOSE
        release = Override(device=DEVICE, seq=2, pressed=False, wall_time_ns=time.time_ns())
        put(session, keys.simulation_button(DEVICE), release)
        bridge.commands.expect(
            lambda m: m.source == "override" and m.command == EXTEND, what="the release"
        )
        encoder_reaches(encoder, below=NEAR_EXTENDED)


def test_a_killed_bridge_leaves_the_motor_to_the_firmware_timeout(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    encoder = collect(keys.sensor(DEVICE, Modality.MOTOR), MotorPositionSample)
    events = collect(keys.events(DEVICE), Event)
    bridge = start_device_path(start_service, tmp_path, with_bridge=True).bridge
    assert bridge is not None
    with intent_feed(session, Intent.OPEN):
        # Kill the bridge while the tendon is on its way: the firmware stops it mid-stroke.
        encoder_reaches(encoder, above=300.0)
        events.drain()  # the firmware also held at power-up, before the bridge's first command
        bridge.kill()
        events.expect(lambda e: e.kind == "firmware_holds_motor", what="the firmware's hold")
        held = still_positions(encoder, 1.0)
    assert held, "no encoder samples after the bridge died"
    assert max(held) - min(held) <= 2.0, f"the motor moved while held: {held[0]}..{held[-1]}"
    assert held[-1] < NEAR_RETRACTED, "the stroke finished: the firmware did not hold"


def test_an_unplugged_port_is_reported_and_reconnected(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    encoder = collect(keys.sensor(DEVICE, Modality.MOTOR), MotorPositionSample)
    events = collect(keys.events(DEVICE), Event)
    bridge = Bridge(collect, DEVICE)
    device = start_device_path(start_service, tmp_path, with_bridge=True).device
    with intent_feed(session, Intent.OPEN) as feed:
        encoder_reaches(encoder, above=NEAR_RETRACTED)
        device.process.send_signal(signal.SIGUSR1)  # the cable is pulled
        lost = expect_events(events, "serial_port_lost", "motor_port_lost")
        for kind, service in (("serial_port_lost", "gateway"), ("motor_port_lost", "motor_bridge")):
            assert (lost[kind].service, lost[kind].severity) == (service, "error")
        state = bridge.states.expect(lambda m: not m.connected, what="motor state unknown")
        assert state.position_counts > NEAR_RETRACTED  # the last known position
        feed.intent = Intent.CLOSE  # decided while unplugged: reaches the motor once back
        device.process.send_signal(signal.SIGUSR2)  # and put back in
        expect_events(events, "serial_port_restored", "motor_port_restored")
        bridge.states.expect(lambda m: m.connected, what="the motor reachable again")
        encoder_reaches(encoder, below=NEAR_EXTENDED)


def test_malformed_downlink_lines_are_counted_and_move_nothing(
    session: zenoh.Session, collect: Collect, start_service: StartService, tmp_path: Path
) -> None:
    encoder = collect(keys.sensor(DEVICE, Modality.MOTOR), MotorPositionSample)
    events = collect(keys.events(DEVICE), Event)
    port = start_device_path(start_service, tmp_path, with_bridge=False).port
    before = still_positions(encoder, 0.3)
    # A second host on the line writing garbage: wrong checksums, unknown types, a command
    # out of range, an overlong line, non-ASCII — and a retract without a valid CRC.
    garbage = [
        b"$C,0,0,2*0000\n", b"$X,1,2,3*1234\n", encode_frame("C", 1, 100, (7,)),
        encode_frame("C", 2, 200, (2, 2)), b"z" * 400 + b"\n", b"\xff\xfe\n", b"hello\n",
    ]  # fmt: skip
    with serial.Serial(str(port), 115_200, timeout=0.1) as line:
        for chunk in garbage:
            line.write(chunk)
    rejected = events.expect(
        lambda e: e.kind == "rejected" and e.details.get("reason") == "device_rx_errors",
        what="the firmware's count of bad downlink lines",
    )
    assert rejected.service == "gateway"
    after = still_positions(encoder, 0.5)
    assert before
    assert after
    assert max(before + after) - min(before + after) <= 2.0, "the motor moved on garbage"
    assert os.path.exists(port)
