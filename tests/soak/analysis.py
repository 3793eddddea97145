"""From what the witness saw and the faults injected, the soak's figures: each fault's hold
and recovery, ticks lost outside the faults' windows, unsafe motor commands, and latency
early and late in the run."""

from __future__ import annotations

import bisect
from collections.abc import Iterable, Sequence

import numpy as np

from tests.soak.faults import Injection
from tests.soak.witness import SOURCES, STALE_NS, DeviceRecord, PresenceChange

# Services whose loss stops the intents: the motor bridge's watchdog must hold the motor.
INTENT_CHAIN = frozenset({"device_emulator", "gateway", "standardiser", "inference"})
# The motor bridge's loss: the device's firmware holds the motor (its heartbeat timeout).
FIRMWARE_HOLDS = frozenset({"motor_bridge"})
RECOVERED_RUN_TICKS = 50  # consecutive classifier ticks on every device: the loop is back
# The soak's measured start: a longer run. On a loaded start the first seconds still lose
# ticks, and the bridge's clock offset, learnt from the fastest feature arrival so far, is
# then late by tens of ms, so it takes intents as fresher than the monitor (which has the
# whole run's fastest arrival) does: a CI run had commands judged 121-124 ms old 0.6-0.9 s
# after a 50-tick run. Those before the start are still reported (start_up_late_commands).
SETTLED_RUN_TICKS = 200
_CLASSIFIER = SOURCES.index("classifier")
_WATCHDOG = SOURCES.index("watchdog")
_EPOCH_RESTART_TICKS = 1_000  # a tick this far back: the device restarted its clock


def hold_ms(injection: Injection, devices: dict[str, DeviceRecord], until_ns: int) -> float | None:
    """How long after the fault every device's motor was held (the slowest device), or None
    when no hold was due (a service off the intents' path) or one never came: for the
    intents' path, the motor bridge's first watchdog command (0 ms when its watchdog already
    held the motor at the fault); for the bridge itself, the gateway's report that the
    device's firmware holds the motor."""
    services = set(injection.fault.services)
    if not services & (INTENT_CHAIN | FIRMWARE_HOLDS):
        return None
    slowest = 0
    for record in devices.values():
        if not services & FIRMWARE_HOLDS:  # the bridge is there to hold it
            start = bisect.bisect_left(record.arrival_ns, injection.started_ns)
            held = [
                record.arrival_ns[index]
                for index in range(start, len(record.arrival_ns))
                if record.source[index] == _WATCHDOG and record.arrival_ns[index] <= until_ns
            ][:1]
            if not held and start > 0 and record.source[start - 1] == _WATCHDOG:
                # Already held when the fault came (a host so loaded that the intents were
                # stale before a kill, in CI): the bridge sends one watchdog command as it
                # holds, then none until a fresh intent. With no hold after the fault, any
                # release after it was the recovery's: intents cannot have kept flowing.
                held = [injection.started_ns]
        else:
            held = [
                arrival for arrival, kind, _ in record.events
                if kind == "firmware_holds_motor" and injection.started_ns <= arrival <= until_ns
            ]  # fmt: skip
        if not held:
            return None
        slowest = max(slowest, min(held) - injection.started_ns)
    return slowest / 1e6


def recovered_at(
    injection: Injection,
    devices: dict[str, DeviceRecord],
    presence: Sequence[PresenceChange],
    run_ticks: int = RECOVERED_RUN_TICKS,
) -> int | None:
    """When the system was whole again after ``injection`` (wall ns): every service it hit
    present again, and every device on a run of ``run_ticks`` consecutive classifier
    commands that started after the fault ended. None: not (yet)."""
    back = _presence_back(injection, presence, devices.keys())
    if back is None:
        return None
    latest = back
    for record in devices.values():
        run_at = _classifier_run_after(record, max(injection.ended_ns, back), run_ticks)
        if run_at is None:
            return None
        latest = max(latest, run_at)
    return latest


def _presence_back(
    injection: Injection, presence: Sequence[PresenceChange], devices: Iterable[str]
) -> int | None:
    if injection.fault.kind != "kill":
        return injection.ended_ns  # a frozen process keeps its sessions and its tokens
    back = injection.ended_ns
    for device in devices:
        for service in injection.fault.services:
            returns = [
                change.arrival_ns for change in presence
                if change.device == device and change.service == service and change.alive
                and change.arrival_ns > injection.started_ns
            ]  # fmt: skip
            if not returns:
                return None
            back = max(back, min(returns))
    return back


def _classifier_run_after(record: DeviceRecord, after_ns: int, run_ticks: int) -> int | None:
    """The arrival of the command completing the first run of ``run_ticks`` consecutive
    classifier ticks that starts after ``after_ns``."""
    start = bisect.bisect_right(record.arrival_ns, after_ns)
    run, previous = 0, None
    for index in range(start, len(record.arrival_ns)):
        if record.source[index] != _CLASSIFIER:
            continue  # a hold or an override between ticks breaks no run of ticks
        tick = record.tick[index]
        run = run + 1 if previous is not None and tick == previous + 1 else 1
        previous = tick
        if run >= run_ticks:
            return record.arrival_ns[index]
    return None


def ticks_lost(
    record: DeviceRecord,
    windows: Sequence[tuple[int, int]],
    from_ns: int,
    gaps: list[tuple[int, int]] | None = None,
) -> tuple[int, int]:
    """(lost outside every window, lost inside one): ticks that no motor command answered,
    after ``from_ns``. A gap is excused when the arrivals on its two sides span a window.
    Each gap outside is appended to ``gaps`` as (the arrival after it, ticks lost)."""
    outside = inside = 0
    newest: int | None = None
    previous_arrival = 0
    start = bisect.bisect_left(record.arrival_ns, from_ns)
    for index in range(start, len(record.arrival_ns)):
        tick, arrival = record.tick[index], record.arrival_ns[index]
        if newest is None or tick < newest - _EPOCH_RESTART_TICKS:
            newest, previous_arrival = tick, arrival
            continue
        if tick > newest + 1:
            gap = tick - newest - 1
            if any(
                start_ns <= arrival and previous_arrival <= end_ns for start_ns, end_ns in windows
            ):
                inside += gap
            else:
                outside += gap
                if gaps is not None:
                    gaps.append((arrival, gap))
        newest = max(newest, tick)
        previous_arrival = arrival
    return outside, inside


def latency_p99_ms(
    devices: dict[str, DeviceRecord],
    windows: Sequence[tuple[int, int]],
    from_ns: int,
    to_ns: int,
    fraction: float = 0.1,
) -> tuple[float | None, float | None]:
    """p99 of sensor → motor latency over the first and over the last ``fraction`` of
    [from_ns, to_ns], every device, outside the faults' windows."""
    span = to_ns - from_ns
    early = (from_ns, from_ns + int(span * fraction))
    late = (to_ns - int(span * fraction), to_ns)

    def p99(between: tuple[int, int]) -> float | None:
        values = [
            latency
            for record in devices.values()
            for arrival, latency in zip(record.latency_arrival_ns, record.latency_ms, strict=True)
            if between[0] <= arrival <= between[1]
            and not any(start <= arrival <= end for start, end in windows)
        ]
        return float(np.percentile(values, 99)) if len(values) >= 100 else None

    return p99(early), p99(late)


# The bridge judges an intent's age when it acts; the monitor sees the command after its
# trip here, which the witness subtracts (the fastest trip of the bridge's motor states just
# before). What the margin still covers: the bridge learns its clock offset from features,
# which reach it a few ms after the sensor readings the monitor learns from, and it may act a
# little before it publishes. Without subtracting the trip, a CI run on a loaded host saw
# commands 121 and 124 ms old on arrival, of ticks the bridge had taken as under 100 ms.
DELIVERY_MARGIN_MS = 20.0


def unsafe_commands(
    unsafe: list[dict[str, object]], injections: Sequence[Injection], from_ns: int
) -> tuple[list[dict[str, object]], list[dict[str, object]]]:
    """(unsafe, late only on the bus): classifier commands that left the motor bridge more
    than its watchdog plus ``DELIVERY_MARGIN_MS`` after their tick was sensed (the age on
    arrival at the monitor, less the trip the bridge's messages were taking then). Those while
    the motor bridge itself was frozen or starved are set apart: it wrote the motor's command
    to the device before it published the message, and only the message waited."""
    counted: list[dict[str, object]] = []
    bus_only: list[dict[str, object]] = []
    for event in unsafe:
        if float(event["age_at_bridge_ms"]) <= STALE_NS / 1e6 + DELIVERY_MARGIN_MS:  # type: ignore[arg-type]
            continue
        arrival = int(event["arrival_ns"])  # type: ignore[call-overload]
        if arrival < from_ns:
            continue  # start-up, before the loop ran: reported as start_up_late_commands
        paused = any(
            i.fault.kind in ("freeze", "starve") and "motor_bridge" in i.fault.services
            and i.started_ns <= arrival <= int(i.figures["recovered_ns"])  # type: ignore[call-overload]
            for i in injections
        )  # fmt: skip
        (bus_only if paused else counted).append(event)
    return counted, bus_only
