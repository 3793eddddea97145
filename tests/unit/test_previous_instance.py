"""What ``orthosis up`` reads of an earlier run before it starts: a busy port's holder, and
the launcher and services a run's directory names."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from orthosis_services.launcher.port_holder import port_holder, port_is_free
from orthosis_services.launcher.previous_instance import find_previous, stop_services


def test_a_listening_port_is_busy_and_names_this_process() -> None:
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        port = listener.getsockname()[1]
        listener.listen()
        assert not port_is_free("127.0.0.1", port)
        holder = port_holder(port)
    assert holder is not None
    assert holder.startswith(f"pid {os.getpid()} (")
    assert port_holder(port) is None  # closed: nobody holds it
    assert port_is_free("127.0.0.1", port)


@pytest.fixture
def sleeper() -> Iterator[subprocess.Popen[bytes]]:
    """A process whose command line says it is the recorder."""
    process = subprocess.Popen(
        [sys.executable, "-c", "import time; time.sleep(600)", "orthosis_services.recorder"]
    )
    yield process
    process.kill()
    process.wait()


def write_run(state: Path, launcher_pid: int, pids: dict[str, int]) -> Path:
    run = state / "logs" / f"20260101T000000Z-{launcher_pid}"
    run.mkdir(parents=True)
    (run / "pids.json").write_text(json.dumps(pids))
    (state / "logs" / "latest").symlink_to(run.name, target_is_directory=True)
    return run


def gone_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


def test_nothing_to_find_in_a_new_state_dir(tmp_path: Path) -> None:
    assert find_previous(tmp_path) is None


def test_a_dead_launchers_running_service_is_found_and_stopped(
    tmp_path: Path, sleeper: subprocess.Popen[bytes]
) -> None:
    dead = gone_pid()
    run = write_run(tmp_path, dead, {"recorder": sleeper.pid, "gateway": gone_pid()})
    previous = find_previous(tmp_path)
    assert previous is not None
    assert (previous.run, previous.launcher_pid) == (run, dead)
    assert not previous.launcher_running
    assert previous.services_running == {"recorder": sleeper.pid}  # the gateway is gone
    assert stop_services(previous.services_running) == []  # it stopped on SIGTERM
    assert sleeper.wait(5) == -signal.SIGTERM


def test_a_pid_reused_by_another_program_is_not_taken_for_the_service(
    tmp_path: Path, sleeper: subprocess.Popen[bytes]
) -> None:
    write_run(tmp_path, gone_pid(), {"motor_bridge": sleeper.pid})  # it says "recorder"
    previous = find_previous(tmp_path)
    assert previous is not None
    assert previous.services_running == {}


def test_a_live_launcher_is_recognised(tmp_path: Path, sleeper: subprocess.Popen[bytes]) -> None:
    # The sleeper's command line names orthosis: it stands for a running launcher.
    write_run(tmp_path, sleeper.pid, {})
    previous = find_previous(tmp_path)
    assert previous is not None
    assert previous.launcher_running
