"""The clinic network of ``tests.deployment.clinic`` (network namespaces, the real ``zenohd``,
mTLS, the deploy files' access control), checked against the issue's goals."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.deployment.clinic import find_zenohd, run_clinic
from tests.deployment.network import NetworkUnavailableError, check_can_build

# .ci/run installs zenohd and sets this: there, a missing zenohd is a failure, not a skip.
REQUIRED = os.environ.get("CI_REQUIRE_CLINIC_DEPLOYMENT") == "1"


@pytest.fixture(scope="module")
def figures(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    zenohd = find_zenohd()
    try:
        check_can_build()
        if zenohd is None:
            raise NetworkUnavailableError(
                "no zenohd (cargo install zenohd --version 1.10.2 --locked)"
            )
    except NetworkUnavailableError as error:
        if REQUIRED:
            pytest.fail(f"the clinic deployment cannot run: {error}")
        pytest.skip(f"the clinic deployment cannot run here: {error}")
    return run_clinic(Path(tmp_path_factory.mktemp("clinic")), zenohd)


# Messages per second: the device's EMG envelope frames come at 50 Hz (docs/serial-protocol.md),
# every tick of the pipeline at 100 Hz.
EXPECTED_HZ = {
    "emg": 50.0, "features": 100.0, "learners": 100.0, "intent": 100.0, "oracle": 100.0,
    "command": 100.0,
}  # fmt: skip


def test_the_monitor_host_sees_every_stage_at_its_rate(figures: dict[str, object]) -> None:
    rates = figures["monitor_hz"]
    assert isinstance(rates, dict)
    assert set(rates) == set(EXPECTED_HZ)
    for stage, hz in rates.items():
        assert 0.95 * EXPECTED_HZ[stage] <= hz <= 1.05 * EXPECTED_HZ[stage], (stage, rates)


def test_no_client_without_a_valid_certificate_connects(figures: dict[str, object]) -> None:
    assert figures["refused"] == {
        "no client certificate": True,
        "another CA's certificate": True,
        "an expired certificate": True,
    }


def test_a_flood_of_connection_attempts_changes_nothing(figures: dict[str, object]) -> None:
    flood = figures["flood"]
    assert isinstance(flood, dict)
    assert flood["refused_clients"] == flood["clients"]
    rates = figures["monitor_hz_after_flood"]
    assert isinstance(rates, dict)
    for stage, hz in rates.items():
        assert 0.95 * EXPECTED_HZ[stage] <= hz <= 1.05 * EXPECTED_HZ[stage], (stage, rates)


def test_a_monitors_writes_are_denied_and_change_nothing(figures: dict[str, object]) -> None:
    forged = figures["forged"]
    assert isinstance(forged, dict)
    assert forged["witnessed"] > 0
    assert forged["let_through"] == []
    assert forged["command_sources"] == ["classifier"]


def test_a_therapists_https_change_is_applied_by_inference(figures: dict[str, object]) -> None:
    change = figures["threshold_change"]
    assert isinstance(change, dict)
    assert change["status"] == 200
    assert change["applied_by_inference"]
    assert change["plain_http_refused"]


@pytest.mark.parametrize("cut", ["short", "long"])
def test_a_cut_device_link_holds_the_motor_and_recovers(
    figures: dict[str, object], cut: str
) -> None:
    # short: 2 s, the links survive; long: 15 s, past the lease, the clients dial again.
    measured = figures if cut == "short" else figures["long_cut"]
    assert isinstance(measured, dict)
    hold_ms = measured["hold_after_link_cut_ms"]
    recovered_s = measured["recovered_after_link_restore_s"]
    assert isinstance(hold_ms, float), measured
    assert isinstance(recovered_s, float), measured
    assert hold_ms <= 100.0
    assert recovered_s <= 5.0
