"""Rejects duplicated and out-of-order sequence numbers per stream, and recognises a restarted
source so that restarting a service resumes the flow instead of being rejected forever.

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
    seq: int
    sensor_time_ns: int | None
    seen_ns: int
    # A run of rejected messages that is consistent with itself: a restarted source.
    candidate_seq: int | None = None
    candidate_sensor_time_ns: int | None = None
    candidate_run: int = 0


class SequenceGuard:
    """Per stream (a concrete key such as ``orthosis/d1/intent``): ``seq`` must increase strictly
    and ``sensor_time_ns`` must not decrease. Gaps are accepted (lossy topics drop samples).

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
        """Accept (None) or reject one message of ``stream``; accepted messages advance it."""
        state = self._streams.get(stream)
        if state is None or received_ns - state.seen_ns > self._resync_after_ns:
            self._streams[stream] = _StreamState(seq, sensor_time_ns, received_ns)
            return None
        state.seen_ns = received_ns
        violation = self._violation(state, seq, sensor_time_ns)
        if violation is None:
            state.seq, state.sensor_time_ns = seq, sensor_time_ns
            state.candidate_seq, state.candidate_run = None, 0
            return None
        if self._continues_candidate(state, seq, sensor_time_ns):
            state.candidate_run += 1
        else:
            state.candidate_run = 1
        state.candidate_seq, state.candidate_sensor_time_ns = seq, sensor_time_ns
        if state.candidate_run >= self._restart_run:
            self._streams[stream] = _StreamState(seq, sensor_time_ns, received_ns)
            return None
        return violation

    def forget(self, stream: str) -> None:
        self._streams.pop(stream, None)

    @staticmethod
    def _violation(
        state: _StreamState, seq: int, sensor_time_ns: int | None
    ) -> SequenceViolation | None:
        if seq == state.seq:
            return SequenceViolation("duplicate_seq", f"seq {seq} was already received")
        if seq < state.seq:
            return SequenceViolation("out_of_order_seq", f"seq {seq} arrived after seq {state.seq}")
        if (
            sensor_time_ns is not None
            and state.sensor_time_ns is not None
            and sensor_time_ns < state.sensor_time_ns
        ):
            return SequenceViolation(
                "time_went_backwards",
                f"sensor_time_ns {sensor_time_ns} of seq {seq} is before "
                f"{state.sensor_time_ns} of seq {state.seq}",
            )
        return None

    @staticmethod
    def _continues_candidate(state: _StreamState, seq: int, sensor_time_ns: int | None) -> bool:
        if state.candidate_seq is None or seq <= state.candidate_seq:
            return False
        previous = state.candidate_sensor_time_ns
        return sensor_time_ns is None or previous is None or sensor_time_ns >= previous
