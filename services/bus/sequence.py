"""Rejects duplicated and out-of-order sequence numbers per stream, and recognises a restarted
source so that restarting a service resumes the flow instead of being rejected forever.

Checking and advancing are separate steps: ``check`` says whether a message may be handled,
``commit`` advances the stream once it was handled. A message the handler then refuses has not
consumed its ``seq``, so a corrected resend of it is accepted.

Pure logic: the caller passes the (monotonic) time at which each message arrived.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SequenceViolation:
    reason: str  # "duplicate_seq", "out_of_order_seq" or "time_went_backwards"
    text: str


@dataclass
class _StreamState:
    seen_ns: int
    # The last committed message; None while the stream has no numbering to hold messages to
    # (nothing committed yet, or the numbering was given up after a silence or a restart).
    seq: int | None = None
    sensor_time_ns: int | None = None
    # A run of rejected messages that is consistent with itself: a restarted source.
    candidate_seq: int | None = None
    candidate_sensor_time_ns: int | None = None
    candidate_run: int = 0


class SequenceGuard:
    """Per stream (a concrete key such as ``orthosis/d1/intent``): ``seq`` must increase strictly
    and ``sensor_time_ns`` must not decrease from one committed message to the next. Gaps are
    accepted (lossy topics drop samples).

    A source is taken to have restarted, and its new numbering is adopted, when the stream was
    silent for ``resync_after_s`` or when ``restart_run`` consecutive rejected messages form a
    valid sequence of their own (a restarted publisher at 100 Hz is never silent for long).
    """

    def __init__(self, *, resync_after_s: float = 1.0, restart_run: int = 5) -> None:
        if restart_run < 2:
            raise ValueError(f"restart_run must be at least 2, got {restart_run}")
        self._resync_after_ns = round(resync_after_s * 1e9)
        self._restart_run = restart_run
        self._streams: dict[str, _StreamState] = {}

    def check(
        self, stream: str, seq: int, sensor_time_ns: int | None, received_ns: int
    ) -> SequenceViolation | None:
        """Whether one message of ``stream`` may be handled: None if so, else why not.

        An acceptable message does not advance the stream: call ``commit`` once it has been
        handled. A rejection is final; it is remembered only to recognise a restarted source.
        """
        state = self._streams.get(stream)
        if state is None or received_ns - state.seen_ns > self._resync_after_ns:
            state = self._streams[stream] = _StreamState(received_ns)
        state.seen_ns = received_ns
        if state.seq is None:
            return None
        violation = _violation(state.seq, state.sensor_time_ns, seq, sensor_time_ns)
        if violation is None:
            return None
        if self._continues_candidate(state, seq, sensor_time_ns):
            state.candidate_run += 1
        else:
            state.candidate_run = 1
        state.candidate_seq, state.candidate_sensor_time_ns = seq, sensor_time_ns
        if state.candidate_run >= self._restart_run:
            # A restarted source: give up the old numbering; the commit adopts the new one.
            self._streams[stream] = _StreamState(received_ns)
            return None
        return violation

    def commit(self, stream: str, seq: int, sensor_time_ns: int | None, received_ns: int) -> None:
        """Advance ``stream`` past a message that ``check`` accepted and its handler handled."""
        self._streams[stream] = _StreamState(received_ns, seq, sensor_time_ns)

    def forget(self, stream: str) -> None:
        self._streams.pop(stream, None)

    @staticmethod
    def _continues_candidate(state: _StreamState, seq: int, sensor_time_ns: int | None) -> bool:
        if state.candidate_seq is None or seq <= state.candidate_seq:
            return False
        previous = state.candidate_sensor_time_ns
        return sensor_time_ns is None or previous is None or sensor_time_ns >= previous


def _violation(
    last_seq: int, last_sensor_time_ns: int | None, seq: int, sensor_time_ns: int | None
) -> SequenceViolation | None:
    if seq == last_seq:
        return SequenceViolation("duplicate_seq", f"seq {seq} was already received")
    if seq < last_seq:
        return SequenceViolation("out_of_order_seq", f"seq {seq} arrived after seq {last_seq}")
    if (
        sensor_time_ns is not None
        and last_sensor_time_ns is not None
        and sensor_time_ns < last_sensor_time_ns
    ):
        return SequenceViolation(
            "time_went_backwards",
            f"sensor_time_ns {sensor_time_ns} of seq {seq} is before "
            f"{last_sensor_time_ns} of seq {last_seq}",
        )
    return None


class AnySequence(SequenceGuard):
    """A guard that rejects nothing, for topics where ``seq`` orders nothing a subscriber
    relies on: motor commands repeat a seq by design (a watchdog hold carries the last
    intent's) and lockstep only needs the highest seen; cues are numbered per calibration."""

    def check(
        self, stream: str, seq: int, sensor_time_ns: int | None, received_ns: int
    ) -> SequenceViolation | None:
        return None


class UncheckedTopics(SequenceGuard):
    """A ``SequenceGuard`` for every stream but those of the ``topics`` named (the key below
    the device, e.g. ``motor/command``), which pass unchecked: for a subscriber that takes an
    ordered stream and one whose seq repeats by design in one inbox."""

    def __init__(
        self, topics: frozenset[str], *, resync_after_s: float = 1.0, restart_run: int = 5
    ) -> None:
        super().__init__(resync_after_s=resync_after_s, restart_run=restart_run)
        self._topics = topics

    def check(
        self, stream: str, seq: int, sensor_time_ns: int | None, received_ns: int
    ) -> SequenceViolation | None:
        parts = stream.split("/", 2)
        if len(parts) == 3 and parts[2] in self._topics:
            return None
        return super().check(stream, seq, sensor_time_ns, received_ns)
