"""Faults injected into a running ``orthosis up`` (real processes, the simulated subject):
the motor never moves on stale intent and holds while the classifier is gone."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable

import zenoh

from orthosis.wire import keys
from orthosis.wire.messages import Event, FeatureVector, MotorCommandMessage
from tests.integration.conftest import Collector
from tests.integration.launcher_harness import Launcher

DEVICE = "sim1"
MS = 1_000_000
WATCHDOG_NS = 100 * MS  # the motor bridge's default
FROZEN_S = 2.0


def test_a_frozen_inference_holds_the_motor_and_its_backlog_never_moves_it(
    launch: Callable[..., Launcher], connect: Callable[[Launcher], zenoh.Session]
) -> None:
    # SIGSTOP is worse than a crash: the process keeps its sockets and its presence, and
    # when it thaws it works off a backlog of old ticks at once.
    services = "gateway,standardiser,inference,oracle,motor_bridge"
    launcher = launch("--source", "simulated", "--services", services, "--seed", "2")
    launcher.wait_up()
    session = connect(launcher)
    commands = Collector(session, keys.motor_command(DEVICE), MotorCommandMessage)
    features = Collector(session, keys.features(DEVICE), FeatureVector)
    events = Collector(session, keys.events(DEVICE), Event)
    commands.expect(lambda m: m.source == "classifier", what="classifier commands", timeout_s=60)
    inference = launcher.pids_file()["inference"]
    os.kill(inference, signal.SIGSTOP)
    try:
        events.expect(lambda e: e.kind == "watchdog_hold", what="the watchdog's hold")
        time.sleep(FROZEN_S)
        features.drain()
        thawed_at_ns = max(m.sensor_time_ns for m in features.seen)
    finally:
        os.kill(inference, signal.SIGCONT)
    # The classifier comes back, on fresh ticks only.
    commands.expect(
        lambda m: m.source == "classifier" and m.sensor_time_ns >= thawed_at_ns,
        what="the classifier back on fresh ticks",
        timeout_s=30,
    )
    commands.drain()
    # Ticks of the freeze's last second: only the thawed backlog can command them, and the
    # bridge must refuse it (older than its watchdog behind the features).
    frozen = range(thawed_at_ns - 1_000 * MS, thawed_at_ns - WATCHDOG_NS)
    stale = [
        m.seq for m in commands.seen if m.source == "classifier" and m.sensor_time_ns in frozen
    ]
    assert stale == [], f"the motor obeyed intents of ticks from the freeze: {stale}"
    assert any(m.source == "watchdog" for m in commands.seen), "no hold command was sent"
    assert launcher.process.poll() is None
    for collector in (commands, features, events):
        collector.close()
    assert launcher.stop() == 0
