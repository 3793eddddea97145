"""Which process holds a TCP port: read from ``/proc`` (Linux), so that a busy port is named
with its holder at once instead of a service timing out on it."""

from __future__ import annotations

import errno
import socket
from pathlib import Path

_LISTEN = "0A"  # TCP state LISTEN in /proc/net/tcp


def port_is_free(host: str, port: int) -> bool:
    """Whether a TCP listener could bind ``host:port`` now (the answer may change at once)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn and Zenoh
        try:
            probe.bind((host, port))
        except OSError as error:
            if error.errno == errno.EADDRINUSE:
                return False
            raise
    return True


def port_holder(port: int, proc: Path = Path("/proc")) -> str | None:
    """``"pid 1234 (python -m orthosis_services.control_plane …)"`` for the process listening on
    TCP ``port``, or None if none is found (not Linux, or another user's process whose file
    descriptors this user cannot read)."""
    inodes = _listening_inodes(port, proc)
    if not inodes:
        return None
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        if inodes & _socket_links(entry):
            return f"pid {entry.name} ({_command_line(entry)})"
    return None


def _socket_links(process: Path) -> set[str]:
    """What the process's file descriptors point to; empty if it is gone or not ours."""
    links: set[str] = set()
    try:
        descriptors = list((process / "fd").iterdir())
    except OSError:
        return links
    for descriptor in descriptors:
        try:
            links.add(str(descriptor.readlink()))
        except OSError:  # closed meanwhile (the listing's own descriptor is one)
            continue
    return links


def _listening_inodes(port: int, proc: Path) -> set[str]:
    inodes = set()
    for table in ("tcp", "tcp6"):
        try:
            lines = (proc / "net" / table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if state == _LISTEN and int(local.rsplit(":", 1)[1], 16) == port:
                inodes.add(f"socket:[{inode}]")
    return inodes


def _command_line(process: Path) -> str:
    try:
        words = (process / "cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    text = " ".join(word.decode(errors="replace") for word in words if word)
    return text if len(text) <= 120 else text[:117] + "..."
