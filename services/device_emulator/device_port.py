"""The emulated device's end of its serial line: the master of a pseudo-terminal, whose slave
is the port the host opens, under a stable name (a symlink, as udev's ``/dev/serial/by-id``
gives a real device), so that a host can reopen it after an unplug.

Like a USB serial device, it sends only while a host has the port open: frames sent with no
host are dropped (counted), so a host that opens the port later starts with the present, not
with a backlog of seconds. The microcontroller never blocks on the host: frames wait in a
transmit buffer of
``TRANSMIT_BUFFER_BYTES``; when it overflows (nobody reads the port) the oldest frames are
dropped whole and counted, so the line never carries half a frame.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import tty
from pathlib import Path

TRANSMIT_BUFFER_BYTES = 2_048  # ~0.16 s of every frame at 100 Hz


class DevicePort:
    """A pty whose slave is reachable at ``link``. ``unplug`` and ``plug`` emulate pulling the
    USB cable and putting it back (the slave's name may change; the link follows)."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.bytes_dropped = 0
        self._pending = bytearray()
        self._master: int | None = None
        self.plug()

    @property
    def plugged(self) -> bool:
        return self._master is not None

    def plug(self) -> None:
        if self._master is not None:
            return
        master, slave = os.openpty()
        # Raw at once, before any host opens it: with the default line discipline the slave
        # would echo the device's own frames back to it as if the host had sent them.
        # (The settings stay with the pty while its master is open.)
        tty.setraw(slave)
        name = os.ttyname(slave)
        os.close(slave)  # from now on only hosts hold it: no host, the master sees a hang-up
        os.set_blocking(master, False)
        self._master = master
        temporary = self.link.with_name(self.link.name + ".new")
        with contextlib.suppress(FileNotFoundError):
            temporary.unlink()
        temporary.symlink_to(name)
        temporary.replace(self.link)  # atomic: a host never sees a half-made link

    def unplug(self) -> None:
        """The cable is pulled: the link disappears and the host's handle hangs up."""
        with contextlib.suppress(FileNotFoundError):
            self.link.unlink()
        if self._master is not None:
            os.close(self._master)
        self._master = None
        self._pending.clear()

    @property
    def host_connected(self) -> bool:
        """Whether a host has the port open (the master hangs up when none has)."""
        if self._master is None:
            return False
        poller = select.poll()
        poller.register(self._master, select.POLLHUP)
        return not any(events & select.POLLHUP for _, events in poller.poll(0))

    def read(self) -> bytes:
        """What the host wrote since the last call (``b""`` when nothing, or unplugged)."""
        if self._master is None:
            return b""
        chunks = []
        while True:
            try:
                chunk = os.read(self._master, 4096)
            except BlockingIOError:
                break
            except OSError as error:
                if error.errno == errno.EIO:  # no host has the port open: nothing to read
                    break
                raise
            if not chunk:
                break
            chunks.append(chunk)
        return b"".join(chunks)

    def write(self, data: bytes) -> None:
        """Queue ``data`` (whole frames) if a host listens, then send what the line takes.
        A full buffer drops its *oldest* whole frames: what a host gets when it starts
        reading is the latest, contiguous with what follows (a host that only writes, the
        motor bridge, keeps the port open without reading it)."""
        if not self.host_connected:
            self._pending.clear()
            self.bytes_dropped += len(data)
            return
        self._pending += data
        excess = len(self._pending) - TRANSMIT_BUFFER_BYTES
        if excess > 0:
            cut = self._pending.find(b"\n", excess - 1) + 1  # through the end of a frame
            cut = len(self._pending) if cut == 0 else cut
            del self._pending[:cut]
            self.bytes_dropped += cut
        self.flush()

    def flush(self) -> None:
        if self._master is None or not self._pending:
            return
        try:
            written = os.write(self._master, self._pending)
        except BlockingIOError:
            return
        except OSError as error:
            if error.errno != errno.EIO:
                raise
            return
        del self._pending[:written]

    def close(self) -> None:
        self.unplug()
