"""When inference may process the next tick of a device: after the oracle's status of the
previous tick and a model of at least that status's version (pipeline contract). Pure logic,
clock passed in.

Live the wait is bounded, so a dead oracle never stops inference. After one wait for a status
runs out, the oracle is taken to be silent and the next ticks do not wait at all (a dead oracle
must not add its timeout to every intent's latency) until a status arrives again. A status
whose model has not arrived is waited for per tick (bounded), and the caller is asked to fetch
that model. In lockstep the wait has no bound; a warning is raised once it lasts long.
"""

from __future__ import annotations

from dataclasses import dataclass

from orthosis_services.bus.notice import Notice


@dataclass(frozen=True)
class Verdict:
    """``proceed``: process the next tick now. ``fetch_model``: a status names a model version
    that has not arrived; ask its queryable. ``events``: to publish."""

    proceed: bool
    events: tuple[Notice, ...] = ()
    fetch_model: bool = False


@dataclass
class OracleBarrier:
    """Barrier of one device. ``wait_ns`` None: lockstep (unbounded). ``enabled`` False: a
    static model, which the oracle never updates."""

    enabled: bool
    wait_ns: int | None
    warn_after_ns: int
    _awaited_seq: int | None = None
    _status_seq: int | None = None
    _status_version: int = 0
    _waiting_since_ns: int | None = None
    _silent: bool = False
    _warned: bool = False
    _last_warning_ns: int | None = None
    timeouts: int = 0
    # An oracle late again and again (a host out of CPU) must not become a storm of events:
    # a warning at most this often, its ``timeouts`` counting those in between.
    warn_interval_ns: int = 1_000_000_000

    def processed(self, seq: int) -> None:
        """Tick ``seq`` was processed; the next one waits for its status."""
        self._awaited_seq = seq
        self._waiting_since_ns = None

    def status(self, seq: int, model_version: int) -> None:
        """An ``OracleStatus`` arrived: the oracle is alive again if it was silent."""
        if self._status_seq is None or seq >= self._status_seq:
            self._status_seq, self._status_version = seq, model_version
        self._silent = False

    def check(self, now_ns: int, model_version: int) -> Verdict:
        """May the next tick be processed now, with the model of ``model_version`` in force?"""
        if not self.enabled or self._awaited_seq is None:
            return Verdict(True)
        have_status = self._status_seq is not None and self._status_seq >= self._awaited_seq
        if have_status and model_version >= self._status_version:
            self._waiting_since_ns = None
            return Verdict(True, self._resumed())
        if self._silent and not have_status:
            return Verdict(True)
        if self._waiting_since_ns is None:
            self._waiting_since_ns = now_ns
        waited_ns = now_ns - self._waiting_since_ns
        missing = "model" if have_status else "status"
        if self.wait_ns is not None and waited_ns >= self.wait_ns:
            self.timeouts += 1
            self._waiting_since_ns = None
            self._silent = missing == "status"
            events = self._warn(missing, waited_ns, now_ns)
            return Verdict(True, events, fetch_model=missing == "model")
        if self.wait_ns is None and waited_ns >= self.warn_after_ns:
            events = self._warn(missing, waited_ns, now_ns)
            return Verdict(False, events, fetch_model=missing == "model")
        return Verdict(False)

    def deadline_ns(self) -> int | None:
        """When ``check`` would next change its mind by itself (None: not waiting)."""
        if self._waiting_since_ns is None:
            return None
        if self.wait_ns is not None:
            return self._waiting_since_ns + self.wait_ns
        return None if self._warned else self._waiting_since_ns + self.warn_after_ns

    def _warn(self, missing: str, waited_ns: int, now_ns: int) -> tuple[Notice, ...]:
        if self._warned:
            return ()
        recently = self._last_warning_ns is not None and (
            now_ns - self._last_warning_ns < self.warn_interval_ns
        )
        if recently:
            return ()
        self._warned = True
        self._last_warning_ns = now_ns
        what = (
            f"the oracle's status of tick {self._awaited_seq}"
            if missing == "status"
            else f"model version {self._status_version} named by the oracle"
        )
        action = (
            "still waiting (lockstep)"
            if self.wait_ns is None
            else "inferring on with the current model"
        )
        return (
            Notice(
                "oracle_wait_timeout",
                "warning",
                f"no {what} after {waited_ns / 1e6:.1f} ms: {action}",
                {"missing": missing, "seq": self._awaited_seq, "timeouts": self.timeouts},
            ),
        )

    def _resumed(self) -> tuple[Notice, ...]:
        if not self._warned:
            return ()
        self._warned = False
        return (
            Notice(
                "oracle_resumed",
                "info",
                f"the oracle is in step again from tick {self._awaited_seq}",
                {"seq": self._awaited_seq, "timeouts": self.timeouts},
            ),
        )
