"""The sd_notify side of a service, against a real AF_UNIX datagram socket standing in for
systemd's (a path in tmp_path, and an abstract one): READY=1 once the service serves,
WATCHDOG=1 only while its loop beats, STOPPING=1 on stop, nothing without NOTIFY_SOCKET."""

from __future__ import annotations

import os
import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from orthosis_services.bus.systemd_notify import (
    Liveness,
    notify_address,
    systemd_notifications,
    watchdog_interval_s,
)

WATCHDOG_USEC = 200_000  # a ping every 0.1 s
TIMEOUT_S = 10.0  # generous: each wait ends as soon as the datagram arrives
QUIET_S = 1.0  # ten ping intervals without a datagram


class NotifySocket:
    """The bound end, as systemd's: ``expect`` waits for the next datagram."""

    def __init__(self, address: str) -> None:
        self.address = address
        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._socket.bind(address)

    def expect(self, timeout_s: float = TIMEOUT_S) -> str:
        self._socket.settimeout(timeout_s)
        try:
            return self._socket.recv(4096).decode()
        except TimeoutError:
            raise AssertionError(f"no datagram within {timeout_s} s") from None

    def assert_quiet(self, timeout_s: float = QUIET_S) -> None:
        self._socket.settimeout(timeout_s)
        try:
            state = self._socket.recv(4096).decode()
        except TimeoutError:
            return
        raise AssertionError(f"unexpected {state!r}")

    def close(self) -> None:
        self._socket.close()


@pytest.fixture
def path_socket(tmp_path: Path) -> Iterator[NotifySocket]:
    bound = NotifySocket(str(tmp_path / "notify"))
    yield bound
    bound.close()


@pytest.fixture
def abstract_socket() -> Iterator[NotifySocket]:
    bound = NotifySocket(f"\0orthosis-test-{os.getpid()}-{threading.get_ident()}")
    yield bound
    bound.close()


def environment(address: str, **extra: str) -> dict[str, str]:
    name = "@" + address[1:] if address.startswith("\0") else address
    return {"NOTIFY_SOCKET": name, "WATCHDOG_USEC": str(WATCHDOG_USEC), **extra}


def test_address_of_a_path_and_of_an_abstract_socket() -> None:
    assert notify_address({"NOTIFY_SOCKET": "/run/systemd/notify"}) == "/run/systemd/notify"
    assert notify_address({"NOTIFY_SOCKET": "@abc"}) == "\0abc"
    assert notify_address({"NOTIFY_SOCKET": ""}) is None
    assert notify_address({}) is None
    assert notify_address({"NOTIFY_SOCKET": "vsock:2:1234"}) is None  # not supported


def test_the_watchdog_interval_is_half_the_timeout_for_this_process_only() -> None:
    pid = os.getpid()
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000"}, pid) == 1.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(pid)}, pid) == 1.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}, pid) is None
    assert watchdog_interval_s({}, pid) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "0"}, pid) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "soon"}, pid) is None


@pytest.mark.parametrize("bound_name", ["path_socket", "abstract_socket"])
def test_ready_then_pings_while_the_loop_beats_then_stopping(
    bound_name: str, request: pytest.FixtureRequest
) -> None:
    bound: NotifySocket = request.getfixturevalue(bound_name)
    liveness, stop = Liveness(), threading.Event()
    with systemd_notifications(stop, liveness, environment(bound.address)) as notifier:
        assert notifier is not None
        bound.assert_quiet(0.3)  # not serving yet: no READY=1, no ping
        liveness.serving()
        assert bound.expect() == "READY=1"
        for _ in range(3):
            liveness.beat()
            assert bound.expect() == "WATCHDOG=1"
        stop.set()
        assert bound.expect() == "STOPPING=1"
    bound.assert_quiet(0.3)  # once only


def test_a_loop_that_stops_beating_stops_the_pings(path_socket: NotifySocket) -> None:
    liveness, stop = Liveness(), threading.Event()
    with systemd_notifications(stop, liveness, environment(path_socket.address)):
        liveness.serving()
        assert path_socket.expect() == "READY=1"
        liveness.beat()
        assert path_socket.expect() == "WATCHDOG=1"
        # Frozen: the notifier's thread runs on, but the loop it vouches for does not.
        path_socket.assert_quiet()
        liveness.beat()  # thawed
        assert path_socket.expect() == "WATCHDOG=1"
        stop.set()
        assert path_socket.expect() == "STOPPING=1"


def test_the_end_of_the_block_says_stopping_when_stop_was_never_set(
    path_socket: NotifySocket,
) -> None:
    liveness = Liveness()
    with systemd_notifications(threading.Event(), liveness, environment(path_socket.address)):
        liveness.serving()
        assert path_socket.expect() == "READY=1"
    assert path_socket.expect() == "STOPPING=1"


def test_a_watchdog_of_another_process_gets_no_ping(path_socket: NotifySocket) -> None:
    liveness, stop = Liveness(), threading.Event()
    other = environment(path_socket.address, WATCHDOG_PID=str(os.getpid() + 1))
    with systemd_notifications(stop, liveness, other):
        liveness.serving()
        assert path_socket.expect() == "READY=1"
        liveness.beat()
        path_socket.assert_quiet()  # beats, but the watchdog is not ours
        stop.set()
        assert path_socket.expect() == "STOPPING=1"


def test_without_notify_socket_nothing_happens() -> None:
    liveness, stop = Liveness(), threading.Event()
    threads = threading.active_count()
    with systemd_notifications(stop, liveness, {"WATCHDOG_USEC": "200000"}) as notifier:
        assert notifier is None
        assert threading.active_count() == threads
        liveness.serving()
        liveness.beat()
        stop.set()


def test_a_socket_nobody_listens_on_is_logged_and_does_not_fail_the_service(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    liveness, stop = Liveness(), threading.Event()
    with systemd_notifications(stop, liveness, environment(str(tmp_path / "gone"))):
        liveness.serving()
        stop.set()
    # The block's end joined the notifier's thread: whatever it tried is logged by now.
    assert "cannot send STOPPING=1" in caplog.text
