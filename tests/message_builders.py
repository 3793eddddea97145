"""Wire messages built with the defaults most tests share, so that a test spells out only the
fields it is about."""

from __future__ import annotations

import time
from collections.abc import Sequence

from orthosis.intents import Intent
from orthosis.wire import keys
from orthosis.wire.messages import DeviceConfig, FeatureVector, IntentMessage, Override, encode
from orthosis.wire.tick_batches import BatchItem, encode_batch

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


def feature_tick(seq: int, sensor_time_ns: int, *, device: str = "d1") -> FeatureVector:
    """A feature tick of one feature: what the motor bridge reads of it is its sensor time."""
    return FeatureVector(
        device=device, seq=seq, sensor_time_ns=sensor_time_ns, feature_names=["e1"],
        features=[0.0], model_version=1,
    )  # fmt: skip


def forged_writes(device: str) -> dict[str, bytes]:
    """What an intruder on the bus would put to move ``device``'s motor or change what the
    pipeline does, by key: both overrides pressed, a config of version 999, an intent (alone
    and in a batch), a motor command, the simulated button."""
    intent = encode(intent_message(seq=0, device=device))
    press = encode(Override(device=device, seq=0, pressed=True, wall_time_ns=time.time_ns()))
    return {
        keys.override(device): press,
        keys.therapist_override(device): press,
        keys.config(device): encode(DeviceConfig(device=device, config_version=999)),
        keys.intent(device): intent,
        keys.batch("intent", "inference"): encode_batch([BatchItem(device, "intent", intent)]),
        keys.motor_command(device): b'{"forged": true}',
        keys.simulation_button(device): b'{"pressed": true}',
    }
