"""The soak in short (``tests.soak``): the whole system, emulated devices in closed loop,
the therapist's API in use, and faults injected while a monitor watches the bus. Every
service is killed in turn (two at once too), the device stalls then floods its backlog, the
motor bridge is starved of CPU. The motor must never act on stale intent, must be held after
every fault on the intents' path, and the system must come back whole each time."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.soak.analysis import FIRMWARE_HOLDS, INTENT_CHAIN
from tests.soak.faults import Fault
from tests.soak.run import SoakPlan, run_soak

# The gateway and the standardiser killed together, three times: two peers restarting at
# once used to dial each other at once and end with no link, so features never came back
# (the fix and its story: orthosis_services.bus.zenoh_config). One kill showed it in about
# half the runs, so the test repeats it.
PEERS_TOGETHER = Fault("kill", ("gateway", "standardiser"))
EVERY_FAULT = (
    Fault("kill", ("inference",)),
    PEERS_TOGETHER,
    Fault("kill", ("motor_bridge",)),
    Fault("freeze", ("device_emulator",), 2.0),  # a stalled source, then its backlog
    Fault("starve", ("motor_bridge",), 3.0),
    PEERS_TOGETHER,
    Fault("kill", ("oracle", "recorder")),
    Fault("kill", ("inference", "motor_bridge")),
    Fault("kill", ("control_plane",)),
    PEERS_TOGETHER,
    Fault("kill", ("device_emulator",)),
)


@pytest.mark.timeout(1200)  # eleven faults, each given up to a minute to recover
def test_every_fault_holds_the_motor_and_the_system_comes_back(tmp_path: Path) -> None:
    # One device: this 2-core host gives `orthosis up` 1.2 cores for one emulated device and
    # 1.5 for two (docs/faults.md), before the soak's monitor, restarts and calibrations. At
    # two, CI runs had p99 latencies of 41-84 ms and a 37 s restart of the control plane, in
    # which the bridge took intents 125-140 ms old (its clock's 10 s window had absorbed the
    # load): a test of the host. The 10- and 60-minute soaks run four devices.
    plan = SoakPlan(minutes=2.0, devices=1, seed=3, faults=EVERY_FAULT)
    figures = run_soak(plan, tmp_path / "soak")
    print(json.dumps(figures, indent=2))  # shown when the test fails
    assert figures["faults_injected"] == len(EVERY_FAULT)
    for fault in figures["faults"]:
        assert fault["recovery_s"] is not None, f"not back within a minute: {fault}"
        hit = set(fault["services"])
        if fault["kind"] in ("kill", "freeze") and hit & (INTENT_CHAIN | FIRMWARE_HOLDS):
            assert fault["hold_ms"] is not None, f"the motor was not held: {fault}"
    assert figures["motor_unsafe_events"] == 0, figures["unsafe"]
    assert figures["monitor_malformed"] == 0
