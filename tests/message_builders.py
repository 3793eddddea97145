"""Wire messages built with the defaults most tests share, so that a test spells out only the
fields it is about."""

from __future__ import annotations

from collections.abc import Sequence

from orthosis.intents import Intent
from orthosis.wire.messages import IntentMessage

MS = 1_000_000


def intent_message(
    seq: int,
    intent: Intent = Intent.OPEN,
    *,
    device: str = "d1",
    sensor_time_ns: int | None = None,
    model_version: int = 1,
    probabilities: Sequence[float] = (0.1, 0.8, 0.1),
) -> IntentMessage:
    """One intent of a 100 Hz stream: unless given, tick ``seq`` is at ``seq`` × 10 ms."""
    return IntentMessage(
        device=device,
        seq=seq,
        sensor_time_ns=seq * 10 * MS if sensor_time_ns is None else sensor_time_ns,
        intent=intent,
        ensemble_probabilities=list(probabilities),
        model_version=model_version,
        config_version=0,
    )
