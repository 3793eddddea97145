"""A real service process under a stand-in for systemd: ``NOTIFY_SOCKET`` names a datagram
socket the test binds, ``WATCHDOG_USEC`` asks for pings. READY=1 comes once its liveliness
tokens exist, WATCHDOG=1 keeps coming while it runs, none while it is frozen (SIGSTOP), they
resume on SIGCONT, and SIGTERM gives STOPPING=1 and exit code 0."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from orthosis.wire import keys

WATCHDOG_USEC = 400_000  # systemd would kill after 0.4 s without a ping
INTERVAL_S = WATCHDOG_USEC / 2e6  # so the service pings every 0.2 s
READY_TIMEOUT_S = 30.0
PING_TIMEOUT_S = 5.0  # generous: each wait ends with the datagram
FROZEN_S = 5 * INTERVAL_S  # no ping in five intervals while stopped
STOP_TIMEOUT_S = 15.0
PRESENCE_TIMEOUT_S = 5.0

# service (package and liveliness name) → its arguments beside --device d1. One per kind of
# loop that beats: serve_devices (motor bridge), the recorder's writer, the gateway's
# in-step streaming of a simulated source.
SERVICES = {
    "motor_bridge": ["--model-version", "1", "--no-query-model"],
    "recorder": ["--directory", "{tmp}/recordings"],
    "gateway": [],
}


class FakeSystemd:
    """The notify socket's bound end; reads fail the test if the service has exited."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._socket.bind(str(path))
        self.process: subprocess.Popen[bytes] | None = None
        self.log_path: Path | None = None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path else ""

    def expect(self, wanted: str, timeout_s: float, *, skipping: str | None = None) -> None:
        """Wait for the datagram ``wanted`` (others but ``skipping`` fail the test)."""
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            # Short reads, so that a service dying fails the test at once.
            self._socket.settimeout(min(remaining, 0.5))
            try:
                state = self._socket.recv(4096).decode()
            except TimeoutError:
                if self.process is not None and self.process.poll() is not None:
                    raise AssertionError(
                        f"exited with {self.process.returncode} before {wanted}:\n{self.log()}"
                    ) from None
                continue
            if state == wanted:
                return
            assert state == skipping, f"{state!r} while waiting for {wanted}:\n{self.log()}"
        raise AssertionError(f"no {wanted} within {timeout_s} s:\n{self.log()}")

    def drain(self) -> None:
        self._socket.setblocking(False)
        try:
            while True:
                self._socket.recv(4096)
        except BlockingIOError:
            pass
        finally:
            self._socket.setblocking(True)

    def assert_quiet(self, timeout_s: float) -> None:
        self._socket.settimeout(timeout_s)
        try:
            state = self._socket.recv(4096).decode()
        except TimeoutError:
            return
        raise AssertionError(f"{state!r} from a stopped process")

    def close(self) -> None:
        self._socket.close()


@pytest.fixture
def systemd(tmp_path: Path) -> Iterator[FakeSystemd]:
    fake = FakeSystemd(tmp_path / "notify")
    yield fake
    if fake.process is not None and fake.process.poll() is None:
        fake.process.send_signal(signal.SIGCONT)
        fake.process.kill()
        fake.process.wait()
    fake.close()


def start(
    systemd: FakeSystemd, router_endpoint: str, service: str, tmp_path: Path
) -> subprocess.Popen[bytes]:
    # The test's router only, and no watchdog of whatever runs the test (WATCHDOG_PID).
    environment = {
        k: v for k, v in os.environ.items() if not k.startswith("ORTHOSIS_") and k != "WATCHDOG_PID"
    }
    environment |= {"NOTIFY_SOCKET": str(systemd.path), "WATCHDOG_USEC": str(WATCHDOG_USEC)}
    args = [arg.format(tmp=tmp_path) for arg in SERVICES[service]]
    command = [sys.executable, "-m", f"orthosis_services.{service}"]
    command += ["--connect", router_endpoint, "--device", "d1", *args]
    systemd.log_path = tmp_path / f"{service}.log"
    with systemd.log_path.open("wb") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=environment)
    systemd.process = process
    return process


def presence_seen(session: zenoh.Session, key: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(reply.ok is not None for reply in session.liveliness().get(key, timeout=1.0)):
            return True
        time.sleep(0.1)
    return False


def wait_stopped(process: subprocess.Popen[bytes]) -> None:
    """Block until the kernel reports the child stopped (not reaped: Popen still owns it)."""
    _, status = os.waitpid(process.pid, os.WUNTRACED)
    assert os.WIFSTOPPED(status), status


def wait_continued(process: subprocess.Popen[bytes]) -> None:
    _, status = os.waitpid(process.pid, os.WCONTINUED)
    assert os.WIFCONTINUED(status), status


@pytest.mark.parametrize("service", sorted(SERVICES))
def test_the_watchdog_pings_only_while_the_service_runs(
    service: str,
    systemd: FakeSystemd,
    router_endpoint: str,
    session: zenoh.Session,
    tmp_path: Path,
) -> None:
    process = start(systemd, router_endpoint, service, tmp_path)
    systemd.expect("READY=1", READY_TIMEOUT_S)
    # Ready means present: the tokens are declared when systemd hears of it. Their
    # declaration then travels to the router, so a query sent at once can overtake it (it
    # did once in CI): ask until the router has it.
    assert presence_seen(session, keys.alive("d1", service), PRESENCE_TIMEOUT_S), systemd.log()

    for _ in range(3):
        systemd.expect("WATCHDOG=1", PING_TIMEOUT_S)

    process.send_signal(signal.SIGSTOP)
    wait_stopped(process)
    systemd.drain()  # sent before it stopped
    systemd.assert_quiet(FROZEN_S)

    process.send_signal(signal.SIGCONT)
    wait_continued(process)
    for _ in range(2):
        systemd.expect("WATCHDOG=1", PING_TIMEOUT_S)

    process.send_signal(signal.SIGTERM)
    systemd.expect("STOPPING=1", PING_TIMEOUT_S, skipping="WATCHDOG=1")
    assert process.wait(STOP_TIMEOUT_S) == 0, systemd.log()
