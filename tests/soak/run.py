"""One soak: ``orthosis up`` with K emulated devices, a monitor witnessing the bus, a
therapist using the API, and faults on a seeded schedule, each given time to recover before
the next; then the figures (``tests.soak.analysis``, ``tests.soak.resources``)."""

from __future__ import annotations

import logging
import random
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from tests.integration.conftest import free_port
from tests.integration.launcher_harness import Launcher, monitor_config, start_launcher
from tests.soak import analysis
from tests.soak.faults import Fault, Injection, inject
from tests.soak.resources import ResourceSampler
from tests.soak.therapist import Therapist, therapist_token
from tests.soak.witness import SOURCES, BusWitness, DeviceRecord, PresenceChange

logger = logging.getLogger("soak")

RECOVERY_TIMEOUT_S = 60.0
WARM_UP_TIMEOUT_S = 120.0
CALIBRATION_WAIT_S = 60.0
_POLL_S = 0.25
PIPELINE = ("device_emulator", "gateway", "standardiser", "inference", "oracle", "motor_bridge")
KILLABLE = (*PIPELINE, "recorder", "control_plane")


def random_faults(rng: random.Random, count: int) -> list[Fault]:
    """A seeded mix: mostly one service killed, some two at once, freezes of the intents'
    path or of the device (a stalled source that then floods its backlog), and the motor
    bridge starved of CPU."""
    faults = []
    for _ in range(count):
        draw = rng.random()
        if draw < 0.55:
            faults.append(Fault("kill", (rng.choice(KILLABLE),)))
        elif draw < 0.7:
            faults.append(Fault("kill", tuple(rng.sample(KILLABLE, 2))))
        elif draw < 0.9:
            service = rng.choice(("device_emulator", "gateway", "standardiser", "inference"))
            faults.append(Fault("freeze", (service,), round(rng.uniform(1.0, 3.0), 1)))
        else:
            faults.append(Fault("starve", ("motor_bridge",), 3.0))
    return faults


@dataclass(frozen=True)
class SoakPlan:
    minutes: float
    devices: int
    seed: int
    faults: Sequence[Fault] | None = None  # None: a random schedule of `fault_count`
    fault_count: int | None = None  # None: one per 45 s of soak
    therapist_interval_s: float = 20.0


def run_soak(plan: SoakPlan, run_dir: Path) -> dict[str, Any]:
    """Run ``plan`` with everything under ``run_dir``; the figures."""
    devices = [f"d{i + 1}" for i in range(plan.devices)]
    rng = random.Random(plan.seed)
    faults = (
        list(plan.faults)
        if plan.faults is not None
        else random_faults(
            rng, plan.fault_count if plan.fault_count is not None else int(plan.minutes * 60 / 45)
        )
    )
    args = [arg for device in devices for arg in ("--device", device)]
    port = free_port()
    launcher = start_launcher(
        run_dir, f"tcp/127.0.0.1:{free_port()}", *args, "--seed", str(plan.seed),
        "--control-plane-port", str(port),
    )  # fmt: skip
    try:
        launcher.wait_up()
        return _soak(plan, launcher, devices, faults, rng, f"http://127.0.0.1:{port}")
    finally:
        code = launcher.stop()
        logger.info("orthosis up exited with %s", code)


def _soak(
    plan: SoakPlan,
    launcher: Launcher,
    devices: list[str],
    faults: list[Fault],
    rng: random.Random,
    url: str,
) -> dict[str, Any]:
    def pids() -> dict[str, int]:
        return {"launcher": launcher.process.pid, **launcher.pids_file()}

    memory = ResourceSampler(pids)
    session = zenoh.open(monitor_config(launcher))
    witness = BusWitness(session)
    therapist = Therapist.of(url, therapist_token(launcher.state_dir), devices, rng)
    injections: list[Injection] = []
    try:
        start_ns = _wait_for_the_loop(witness, devices)
        deadline = time.monotonic() + plan.minutes * 60.0
        spacing_s = plan.minutes * 60.0 / (len(faults) + 1)
        next_fault = time.monotonic() + spacing_s
        next_action = time.monotonic() + plan.therapist_interval_s / 2
        # A schedule given fault by fault is run to its end, however long recoveries take; a
        # random one ends with the soak's minutes: each fault's wait for recovery lengthens its
        # spacing, so the later ones may not fit (``faults_injected`` says how many did).
        given = plan.faults is not None
        while (now := time.monotonic()) < deadline or (given and faults):
            if faults and now >= next_fault:
                quiet = therapist.wait_until_no_calibration(CALIBRATION_WAIT_S)
                injection = inject(faults.pop(0), pids)
                injection.figures["during_calibration"] = not quiet
                logger.info("injected %s", injection.fault.describe())
                _await_recovery(witness, injection)
                injections.append(injection)
                next_fault = time.monotonic() + spacing_s
            elif now >= next_action:
                logger.info("therapist: %s", therapist.act())
                next_action = time.monotonic() + plan.therapist_interval_s
            else:
                time.sleep(min(_POLL_S, max(0.0, min(next_fault, next_action) - now)))
        end_ns = time.time_ns()
    finally:
        therapist.close()
        witness.close()
        session.close()  # type: ignore[no-untyped-call]  # stub lacks "-> None"
        memory.close()
    return _figures(plan, witness, injections, therapist, memory, start_ns, end_ns)


def _wait_for_the_loop(witness: BusWitness, devices: list[str]) -> int:
    """Wait until every device is on a run of ``SETTLED_RUN_TICKS`` classifier commands;
    the measured start."""
    begun = Injection(Fault("freeze", ()), {}, time.time_ns(), time.time_ns())
    deadline = time.monotonic() + WARM_UP_TIMEOUT_S
    while time.monotonic() < deadline:
        records, presence = witness.snapshot()
        if set(devices) <= records.keys():
            at = analysis.recovered_at(begun, records, presence, analysis.SETTLED_RUN_TICKS)
            if at is not None:
                return at
        time.sleep(_POLL_S)
    records, presence = witness.snapshot()
    raise TimeoutError(
        f"not every device ran its classifier loop within {WARM_UP_TIMEOUT_S} s: "
        + "; ".join(_what_arrived(device, records.get(device), presence) for device in devices)
    )


def _what_arrived(
    device: str, record: DeviceRecord | None, presence: Sequence[PresenceChange]
) -> str:
    """What the monitor saw of ``device``: its motor commands by source, who is present."""
    present = sorted({c.service for c in presence if c.device == device and c.alive})
    if record is None:
        return f"{device}: no motor command, present {present}"
    sources = Counter(SOURCES[index] for index in record.source)
    return f"{device}: motor commands {dict(sources)}, present {present}"


def _await_recovery(witness: BusWitness, injection: Injection) -> None:
    deadline = time.monotonic() + RECOVERY_TIMEOUT_S
    while time.monotonic() < deadline:
        records, presence = witness.snapshot()
        if (at := analysis.recovered_at(injection, records, presence)) is not None:
            injection.figures["recovery_s"] = (at - injection.started_ns) / 1e9
            injection.figures["recovered_ns"] = at
            return
        time.sleep(_POLL_S)
    injection.figures["recovery_s"] = None
    injection.figures["recovered_ns"] = time.time_ns()


def _figures(
    plan: SoakPlan,
    witness: BusWitness,
    injections: list[Injection],
    therapist: Therapist,
    memory: ResourceSampler,
    start_ns: int,
    end_ns: int,
) -> dict[str, Any]:
    records, _presence = witness.snapshot()
    windows = [(i.started_ns, int(i.figures["recovered_ns"])) for i in injections]  # type: ignore[call-overload]
    gaps: dict[str, list[tuple[int, int]]] = {device: [] for device in records}
    lost = {
        device: analysis.ticks_lost(records[device], windows, start_ns, gaps[device])
        for device in records
    }
    old_commands = [
        {"device": device, "at_s": (event["arrival_ns"] - start_ns) / 1e9, **event}
        for device, record in records.items()
        for event in record.unsafe
    ]
    unsafe, bus_only = analysis.unsafe_commands(old_commands, injections, start_ns)
    start_up_late = [c for c in old_commands if int(c["arrival_ns"]) < start_ns]
    faults = []
    for injection in injections:
        recovered_ns = int(injection.figures["recovered_ns"])  # type: ignore[call-overload]
        faults.append({
            "fault": injection.fault.describe(),
            "kind": injection.fault.kind,
            "services": list(injection.fault.services),
            "at_s": (injection.started_ns - start_ns) / 1e9,
            "hold_ms": analysis.hold_ms(injection, records, recovered_ns),
            "recovery_s": injection.figures["recovery_s"],
            "during_calibration": injection.figures["during_calibration"],
        })  # fmt: skip
    early, late = analysis.latency_p99_ms(records, windows, start_ns, end_ns)
    slopes = memory.slopes_mb_per_hour()
    actions = therapist.done
    return {
        "minutes": plan.minutes,
        "devices": plan.devices,
        "seed": plan.seed,
        "rss_mb_slope_per_hour": {s: f["slope_mb_per_hour"] for s, f in slopes.items()},
        "memory": slopes,
        "cpu_percent_of_a_core": memory.cpu_percent(),
        "ticks_lost": sum(outside for outside, _ in lost.values()),
        "gaps_outside_faults": [
            {"device": device, "at_s": (arrival - start_ns) / 1e9, "ticks": ticks}
            for device, found in gaps.items()
            for arrival, ticks in found[:20]
        ],
        "ticks_lost_in_fault_windows": sum(inside for _, inside in lost.values()),
        "ticks_answered": sum(len(r.tick) for r in records.values()),
        "motor_unsafe_events": len(unsafe),
        "oldest_classifier_command_ms": {d: r.oldest_command_ms for d, r in records.items()},
        "unsafe": unsafe[:20],
        "late_on_the_bus_while_the_bridge_was_paused": len(bus_only),
        "start_up_late_commands": start_up_late[:20],
        "p99_latency_ms_first_10pct": early,
        "p99_latency_ms_last_10pct": late,
        "faults_injected": len(injections),
        "recovered": sum(1 for i in injections if i.figures["recovery_s"] is not None),
        "faults": faults,
        "therapist_actions": len(actions),
        "therapist_actions_failed": [
            a for a in actions if a["status"] is None or a["status"] >= 400
        ],
        "monitor_malformed": witness.malformed,
    }
