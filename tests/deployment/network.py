"""Machines of a test clinic as Linux network namespaces: a router namespace in the middle,
one veth pair to each host, addresses only inside namespaces this module created (root
only). Host ``i`` is ``10.77.i.2``; the router is ``10.77.i.1`` on host ``i``'s link, so the
router's link to a host can be cut (``ip link set down``) and restored."""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

ROUTER = "router"


class NetworkUnavailableError(RuntimeError):
    """This machine cannot build the namespaces (not root, no ``ip``)."""


def check_can_build() -> None:
    """Raises ``NetworkUnavailableError`` saying what is missing."""
    if os.geteuid() != 0:
        raise NetworkUnavailableError("network namespaces need root")
    if shutil.which("ip") is None:
        raise NetworkUnavailableError("no `ip` command (iproute2)")


def _ip(*args: str) -> None:
    completed = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    if completed.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {completed.stderr.strip()}")


@dataclass
class Clinic:
    """The namespaces of ``hosts`` around a router; ``close`` removes all of it."""

    hosts: Sequence[str]
    tag: str = field(default_factory=lambda: secrets.token_hex(3))
    processes: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def namespace(self, host: str) -> str:
        return f"orth-{self.tag}-{host}"

    def index(self, host: str) -> int:
        return list(self.hosts).index(host) + 1

    def address(self, host: str) -> str:
        """The host's own address on its link."""
        return f"10.77.{self.index(host)}.2"

    def router_address(self, host: str) -> str:
        """The router's address on ``host``'s link: where that host connects."""
        return f"10.77.{self.index(host)}.1"

    def _router_side(self, host: str) -> str:
        return f"r{self.index(host)}-{self.tag}"

    def build(self) -> None:
        check_can_build()
        for name in [ROUTER, *self.hosts]:
            _ip("netns", "add", self.namespace(name))
            _ip("-n", self.namespace(name), "link", "set", "lo", "up")
        router = self.namespace(ROUTER)
        for host in self.hosts:
            outer, inner = self._router_side(host), f"h{self.index(host)}-{self.tag}"
            _ip("link", "add", outer, "netns", router, "type", "veth", "peer", "name", inner,
                "netns", self.namespace(host))  # fmt: skip
            _ip("-n", router, "addr", "add", f"{self.router_address(host)}/24", "dev", outer)
            _ip("-n", self.namespace(host), "addr", "add", f"{self.address(host)}/24",
                "dev", inner)  # fmt: skip
            _ip("-n", router, "link", "set", outer, "up")
            _ip("-n", self.namespace(host), "link", "set", inner, "up")

    def run(
        self, host: str, argv: Sequence[str], *, log: IO[bytes] | None = None, **options: Any
    ) -> subprocess.Popen[bytes]:
        """Start ``argv`` inside ``host``'s namespace; stopped by ``close``."""
        process = subprocess.Popen(
            ["ip", "netns", "exec", self.namespace(host), *argv],
            stdout=log if log is not None else subprocess.PIPE,
            stderr=subprocess.STDOUT if log is not None else subprocess.PIPE,
            **options,
        )
        self.processes.append(process)
        return process

    def output_of(self, host: str, argv: Sequence[str], timeout_s: float = 60.0) -> str:
        """Run ``argv`` in ``host`` to completion; its stdout (raises on failure)."""
        completed = subprocess.run(
            ["ip", "netns", "exec", self.namespace(host), *argv],
            capture_output=True, text=True, timeout=timeout_s, check=False,
        )  # fmt: skip
        if completed.returncode != 0:
            raise RuntimeError(f"{argv} in {host} failed:\n{completed.stderr[-3000:]}")
        return completed.stdout

    def cut(self, host: str) -> None:
        """Link down between ``host`` and the router (the router's end)."""
        _ip("-n", self.namespace(ROUTER), "link", "set", self._router_side(host), "down")

    def restore(self, host: str) -> None:
        _ip("-n", self.namespace(ROUTER), "link", "set", self._router_side(host), "up")

    def close(self, stop_timeout_s: float = 15.0) -> None:
        for process in reversed(self.processes):
            if process.poll() is None:
                process.terminate()
        for process in reversed(self.processes):
            try:
                process.wait(stop_timeout_s)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        for name in [ROUTER, *self.hosts]:  # deleting a namespace deletes its veth ends
            subprocess.run(["ip", "netns", "delete", self.namespace(name)], check=False)


def log_path(directory: Path, name: str) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    return directory / f"{name}.log"
