"""``orthosis up`` as a real process, for the tests that run it: starting it on a free port
with a fresh state dir, waiting for its banner, its children, its files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from orthosis_services.launcher.bus_access import MONITOR_CONFIG_NAME

UP_TIMEOUT_S = 180.0  # six interpreters importing numpy/scipy/zenoh on two cores, plus training
STOP_TIMEOUT_S = 60.0


def launcher_command() -> list[str]:
    return [sys.executable, "-m", "orthosis_services.cli.main", "up"]


def process_exists(pid: int) -> bool:
    """True while ``pid`` runs (a zombie awaiting its reaper counts as gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def children_of(pid: int) -> dict[int, str]:
    """The running child processes of ``pid`` and their command lines, from /proc."""
    children = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            command = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
        except (FileNotFoundError, ProcessLookupError):
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            children[int(entry.name)] = command
    return children


def wait_until_gone(pids: list[int], timeout_s: float = 10.0) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while (alive := [pid for pid in pids if process_exists(pid)]) and time.monotonic() < deadline:
        time.sleep(0.05)
    return alive


@dataclass
class Launcher:
    process: subprocess.Popen[bytes]
    endpoint: str
    state_dir: Path
    stdout: Path
    stderr: Path

    def output(self) -> str:
        return (
            f"stdout:\n{self.stdout.read_text(errors='replace')}\n"
            f"stderr:\n{self.stderr.read_text(errors='replace')}"
        )

    def wait_up(self, timeout_s: float = UP_TIMEOUT_S) -> str:
        """Wait for the "orthosis is up" banner; return stdout. Fails at once if it exits."""
        deadline = time.monotonic() + timeout_s
        while "orthosis is up" not in (text := self.stdout.read_text(errors="replace")):
            code = self.process.poll()
            assert code is None, f"the launcher exited with {code}:\n{self.output()}"
            assert time.monotonic() < deadline, f"not up within {timeout_s} s:\n{self.output()}"
            time.sleep(0.05)
        return text

    def stop(self) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            return -9

    def pids_file(self) -> dict[str, int]:
        data: dict[str, int] = json.loads((self.state_dir / "logs/latest/pids.json").read_text())
        return data

    def recordings(self) -> list[Path]:
        return sorted((self.state_dir / "recordings").glob("*.mcap"))


def monitor_config(launcher: Launcher) -> zenoh.Config:
    """The read-only client config the launcher wrote for monitors."""
    return zenoh.Config.from_file(str(launcher.state_dir / MONITOR_CONFIG_NAME))


def start_launcher(
    run: Path, endpoint: str, *args: str, env: dict[str, str] | None = None
) -> Launcher:
    """``orthosis up *args`` listening on ``endpoint``, with its state, output and logs under
    ``run`` (created). Only the test's settings reach it: whatever ORTHOSIS_* the developer's
    shell exports is dropped."""
    run.mkdir(parents=True)
    stdout, stderr = run / "stdout.txt", run / "stderr.txt"
    command = [*launcher_command(), "--listen", endpoint, "--state-dir", str(run / "state")]
    clean = {k: v for k, v in os.environ.items() if not k.startswith("ORTHOSIS_")}
    with stdout.open("wb") as out, stderr.open("wb") as err:
        process = subprocess.Popen(
            [*command, *args], stdout=out, stderr=err, env={**clean, **(env or {})}
        )
    return Launcher(process, endpoint, run / "state", stdout, stderr)
