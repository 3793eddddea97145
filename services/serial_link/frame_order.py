"""Sequence and clock checks per frame type, the same on both ends of the serial line: SEQ
must advance by one (a jump is frames lost, the frame is still used; a repeat or an older
SEQ is refused) and TIME_US must not go back (the EMG clock, which drives the ticks, must
advance). A boot (the sender restarted) forgets everything."""

from __future__ import annotations

from dataclasses import dataclass

from orthosis_services.serial_link.frames import SEQ_MODULUS, Frame, FrameError

STRICTLY_ADVANCING = frozenset({"E", "R"})


@dataclass
class _TypeState:
    seq: int
    time_us: int


class FrameOrder:
    """Feed every valid frame of one direction to ``check``."""

    def __init__(self) -> None:
        self._types: dict[str, _TypeState] = {}

    def reset(self) -> None:
        """The sender (re)booted: its sequences and clocks start again."""
        self._types.clear()

    def check(self, frame: Frame) -> int:
        """How many frames of this type were lost just before ``frame`` (usually 0), or
        ``FrameError`` (``out_of_order_seq``, ``time_went_backwards``) when it is unusable."""
        state = self._types.get(frame.frame_type)
        if state is None:
            self._types[frame.frame_type] = _TypeState(frame.seq, frame.time_us)
            return 0
        ahead = (frame.seq - state.seq) % SEQ_MODULUS
        if ahead == 0 or ahead >= SEQ_MODULUS // 2:
            raise FrameError(
                "out_of_order_seq",
                f"{frame.frame_type} frame seq {frame.seq} after seq {state.seq}",
            )
        strictly = frame.frame_type in STRICTLY_ADVANCING
        if frame.time_us < state.time_us or (strictly and frame.time_us == state.time_us):
            state.seq = frame.seq  # the frame arrived; only its time is unusable
            raise FrameError(
                "time_went_backwards",
                f"{frame.frame_type} frame seq {frame.seq} at {frame.time_us} us does not "
                f"advance past {state.time_us} us",
            )
        state.seq, state.time_us = frame.seq, frame.time_us
        return ahead - 1
