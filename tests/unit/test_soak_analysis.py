"""The soak's own judgement (``tests.soak``): what it calls a tick lost, a hold, a recovery,
and the faults its command line accepts. The soak tests the system by these rules, so they
are tested on records built by hand."""

from __future__ import annotations

import argparse
import os
import time

import pytest

from tests.soak import analysis, resources
from tests.soak.__main__ import parse_fault
from tests.soak.faults import Fault, Injection
from tests.soak.witness import (
    SOURCES,
    STALE_NS,
    DeviceRecord,
    PresenceChange,
    bridge_trip_ns,
)

MS = 1_000_000


def record_of(commands: list[tuple[int, int, str]]) -> DeviceRecord:
    """A device's record from (arrival ms, tick, source) triples."""
    record = DeviceRecord()
    for arrival_ms, tick, source in commands:
        record.arrival_ns.append(arrival_ms * MS)
        record.tick.append(tick)
        record.source.append(SOURCES.index(source))
    return record


def classifier_run(first_tick: int, count: int, from_ms: int) -> list[tuple[int, int, str]]:
    return [(from_ms + 10 * i, first_tick + i, "classifier") for i in range(count)]


def test_a_gap_outside_every_fault_window_is_lost_and_one_inside_is_excused() -> None:
    record = record_of(
        classifier_run(0, 10, 0)  # ticks 0..9
        + classifier_run(13, 5, 130)  # 10..12 lost, at 130 ms: no window there
        + classifier_run(30, 5, 300)  # 18..29 lost, across the window below
    )
    gaps: list[tuple[int, int]] = []
    outside, inside = analysis.ticks_lost(record, [(200 * MS, 250 * MS)], 0, gaps)
    assert (outside, inside) == (3, 12)
    assert gaps == [(130 * MS, 3)]


def test_a_device_that_restarts_its_clock_loses_no_ticks() -> None:
    record = record_of(classifier_run(50_000, 5, 0) + classifier_run(0, 5, 100))
    assert analysis.ticks_lost(record, [], 0) == (0, 0)


def test_recovery_needs_every_killed_service_present_again_and_a_run_of_classifier_ticks() -> None:
    fault = Injection(Fault("kill", ("gateway",)), {}, started_ns=1_000 * MS, ended_ns=1_000 * MS)
    ticks = analysis.RECOVERED_RUN_TICKS
    record = record_of(
        [*classifier_run(0, 10, 0), (1_100, 10, "watchdog"), *classifier_run(200, ticks, 2_000)]
    )
    assert analysis.recovered_at(fault, {"d1": record}, []) is None  # never seen back
    back = [PresenceChange(1_500 * MS, "d1", "gateway", alive=True)]
    completed = (2_000 + 10 * (ticks - 1)) * MS
    assert analysis.recovered_at(fault, {"d1": record}, back) == completed
    short = record_of(classifier_run(200, ticks - 1, 2_000))
    assert analysis.recovered_at(fault, {"d1": short}, back) is None


def test_a_hold_is_the_bridges_first_watchdog_command_after_the_fault() -> None:
    fault = Injection(Fault("kill", ("inference",)), {}, started_ns=1_000 * MS)
    record = record_of([(900, 1, "watchdog"), (1_050, 2, "classifier"), (1_097, 3, "watchdog")])
    assert analysis.hold_ms(fault, {"d1": record}, until_ns=5_000 * MS) == 97.0
    off_the_path = Injection(Fault("kill", ("recorder",)), {}, started_ns=1_000 * MS)
    assert analysis.hold_ms(off_the_path, {"d1": record}, until_ns=5_000 * MS) is None


def test_a_motor_the_watchdog_already_held_at_the_fault_is_held_at_once() -> None:
    fault = Injection(Fault("kill", ("inference",)), {}, started_ns=1_000 * MS)
    held = record_of([(800, 1, "classifier"), (900, 1, "watchdog"), (3_000, 200, "classifier")])
    assert analysis.hold_ms(fault, {"d1": held}, until_ns=5_000 * MS) == 0.0
    never_held = record_of([(900, 1, "classifier"), (3_000, 200, "classifier")])
    assert analysis.hold_ms(fault, {"d1": never_held}, until_ns=5_000 * MS) is None


@pytest.mark.parametrize(
    ("text", "fault"),
    [
        ("kill:gateway+standardiser", Fault("kill", ("gateway", "standardiser"))),
        ("freeze:inference:2", Fault("freeze", ("inference",), 2.0)),
        ("starve:motor_bridge:3.5", Fault("starve", ("motor_bridge",), 3.5)),
    ],
)
def test_the_command_line_names_faults(text: str, fault: Fault) -> None:
    assert parse_fault(text) == fault


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("bake:gateway", "KIND:SERVICE"),
        ("kill:", "KIND:SERVICE"),
        ("kill:gateway+nobody", "nobody"),
        ("freeze:inference:soon", "'soon' is not seconds"),
    ],
)
def test_a_malformed_fault_is_refused_naming_what_is_wrong(text: str, named: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError, match=named):
        parse_fault(text)


def test_a_command_is_unsafe_by_its_age_when_it_left_the_bridge() -> None:
    limit = STALE_NS / 1e6 + analysis.DELIVERY_MARGIN_MS
    late_on_arrival: dict[str, object] = {
        "arrival_ns": 2_000 * MS,
        "age_ms": limit + 10,
        "trip_ms": 15.0,
    }
    late_on_arrival["age_at_bridge_ms"] = limit - 5  # the trip here made it look late
    stale: dict[str, object] = {
        "arrival_ns": 2_100 * MS,
        "age_ms": limit + 10,
        "age_at_bridge_ms": limit + 1,
    }
    before_the_loop: dict[str, object] = {
        "arrival_ns": 500 * MS,
        "age_ms": limit + 50,
        "age_at_bridge_ms": limit + 50,
    }
    counted, bus_only = analysis.unsafe_commands(
        [late_on_arrival, stale, before_the_loop], [], from_ns=1_000 * MS
    )
    assert (counted, bus_only) == ([stale], [])
    starved = Injection(Fault("starve", ("motor_bridge",), 3.0), {}, started_ns=1_900 * MS)
    starved.figures["recovered_ns"] = 3_000 * MS
    assert analysis.unsafe_commands([stale], [starved], from_ns=1_000 * MS) == ([], [stale])


def test_a_commands_trip_is_from_its_own_stamp_or_else_the_fastest_recent_state() -> None:
    now = 5_000 * MS
    # Decided 40 ms ago, then it waited in the bridge's batch: the states' trips do not count.
    stamped = {"wall_time_ns": now - 40 * MS}
    states = [(now - 50 * MS, 3 * MS), (now - 10 * MS, 2 * MS), (now - 500 * MS, 1 * MS)]
    assert bridge_trip_ns(stamped, states, now) == 40 * MS
    # Unstamped (an older bridge): the fastest trip of the last 100 ms, never below zero.
    assert bridge_trip_ns({}, states, now) == 2 * MS
    assert bridge_trip_ns({}, [(now, -1 * MS)], now) == 0
    assert bridge_trip_ns({}, [], now) == 0


def test_cpu_is_read_from_proc_and_summed_over_a_services_instances() -> None:
    before = resources.cpu_seconds(os.getpid())
    deadline = time.process_time() + 0.2
    while time.process_time() < deadline:
        pass  # burn 0.2 s of this process's CPU
    after = resources.cpu_seconds(os.getpid())
    assert before is not None
    assert after is not None
    assert after - before >= 0.15  # clock ticks are 10 ms
    assert resources.cpu_seconds(2**22 + 1) is None  # beyond pid_max: no such process

    sampler = resources.ResourceSampler(dict)  # nothing to sample: filled by hand below
    sampler.close()
    assert sampler.cpu_percent() == {}
    # Two instances of inference (killed and restarted) and one bridge, over 10 s of samples.
    sampler.cpu[("inference", 1)] = [(100.0, 5.0), (104.0, 6.0)]
    sampler.cpu[("inference", 2)] = [(105.0, 0.5), (110.0, 2.0)]
    sampler.cpu[("motor_bridge", 3)] = [(100.0, 1.0), (110.0, 3.0)]
    assert sampler.cpu_percent() == pytest.approx({"inference": 25.0, "motor_bridge": 20.0})
