"""The therapists' override of each device (the page's "hold to open"): an ``Override`` on
``keys.therapist_override``, lossless, audited, one call at a time per device.

The audit log, where every published override is written with its seq, is also what a
restarted control plane starts from: the state last published (a control plane killed while
pressed shows it pressed, so that it can be released) and the seq. ``seq`` counts the
device's overrides by one, so it strictly increases, as the motor bridge's sequence check
demands, and has no gaps, which a recording would count as lost messages (a wall-clock seq
would look like millions lost). It costs no disk write before publishing: the audit entry
follows the publication. Should the control plane die between the two, the restart reuses
that one seq; the bridge's check forgets a stream silent for a second, which any restart is,
so it is still followed.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeGuard

import zenoh

from orthosis.wire import keys
from orthosis.wire.messages import Override
from orthosis_services.bus import Delivery, publish
from orthosis_services.control_plane.api_models import OverrideView
from orthosis_services.control_plane.auth import Principal
from orthosis_services.control_plane.device_status import DeviceStatusBoard
from orthosis_services.control_plane.errors import PublishFailedError
from orthosis_services.control_plane.store import AuditEntry, AuditRow, Store

logger = logging.getLogger(__name__)

# Who the audit log names for what the control plane does on its own (the shutdown release).
SELF_NAME, SELF_ROLE = "control_plane", "service"
PRESSED_ACTION, RELEASED_ACTION = "override_pressed", "override_released"


@dataclass(frozen=True)
class _Published:
    pressed: bool
    seq: int
    wall_time_ns: int
    by: str


class TherapistOverrides:
    """Publishes and remembers each device's therapist override; safe from any thread."""

    def __init__(
        self,
        session: zenoh.Session,
        store: Store,
        board: DeviceStatusBoard,
        *,
        wall_clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self._session = session
        self._store = store
        self._board = board
        self._wall_clock_ns = wall_clock_ns
        self._guard = threading.Lock()
        self._locks: dict[str, threading.Lock] = {}
        # Read once here, not on a first press: the hand must not wait for the database.
        latest = store.latest_audited((PRESSED_ACTION, RELEASED_ACTION))
        self._published: dict[str, _Published] = {
            device: published
            for device, row in latest.items()
            if (published := _published_of(row)) is not None
        }

    def set(self, device: str, pressed: bool, who: Principal) -> OverrideView:
        """Publish ``pressed`` for ``device`` (every call, a repeat too: a bridge restarted
        meanwhile learns the state), then audit it; the state published."""
        return self._set(device, pressed, who.name, who.role.value)

    def _set(self, device: str, pressed: bool, name: str, role: str) -> OverrideView:
        with self._lock_of(device):
            before = self._last(device)
            now_ns = self._wall_clock_ns()
            seq = 1 if before is None else before.seq + 1  # consumed only once published
            message = Override(device=device, seq=seq, pressed=pressed, wall_time_ns=now_ns)
            # Published before it is written down: the hand must not wait for the disk.
            try:
                publish(self._session, keys.therapist_override(device), message, Delivery.COMMAND)
            except zenoh.ZError as error:
                raise PublishFailedError(
                    f"the override of {device!r} could not be published: {error}"
                ) from None
            published = _Published(pressed, seq, now_ns, name)
            with self._guard:
                self._published[device] = published
            self._store.audit(
                AuditEntry(
                    name, role, device,
                    PRESSED_ACTION if pressed else RELEASED_ACTION,
                    {"pressed": before is not None and before.pressed},
                    {"pressed": pressed, "seq": seq, "wall_time_ns": now_ns},
                )
            )  # fmt: skip
            return self._view(device, published)

    def view(self, device: str) -> OverrideView:
        return self._view(device, self._last(device))

    def pressed(self, device: str) -> bool:
        last = self._last(device)
        return last is not None and last.pressed

    def close(self) -> None:
        """Release every override still pressed: once this control plane is gone nobody could
        release it from a page, and the classifier would stay locked out. Never raises."""
        with self._guard:
            held = [device for device, last in self._published.items() if last.pressed]
        for device in held:
            try:
                self._set(device, False, SELF_NAME, SELF_ROLE)
            except Exception:  # shutting down: the next device must still be released
                logger.exception("%s: could not release the therapist override", device)

    def _last(self, device: str) -> _Published | None:
        with self._guard:
            return self._published.get(device)

    def _lock_of(self, device: str) -> threading.Lock:
        with self._guard:
            return self._locks.setdefault(device, threading.Lock())

    def _view(self, device: str, published: _Published | None) -> OverrideView:
        return OverrideView(
            device=device,
            pressed=published is not None and published.pressed,
            seq=None if published is None else published.seq,
            wall_time_ns=None if published is None else published.wall_time_ns,
            by=None if published is None else published.by,
            motor_bridge_online="motor_bridge" in self._board.services(device),
        )


def _published_of(row: AuditRow) -> _Published | None:
    """What an audited override published; None for an entry that does not say (written by
    hand, or damaged): its device then starts released from seq 1, which the bridge's
    sequence check follows after a restart's silence."""
    after = row.after if isinstance(row.after, dict) else {}
    pressed, seq, wall_time_ns = after.get("pressed"), after.get("seq"), after.get("wall_time_ns")
    if isinstance(pressed, bool) and _is_count(seq) and _is_count(wall_time_ns):
        return _Published(pressed, seq, wall_time_ns, row.who)
    return None


def _is_count(value: object) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0
