"""The batch format the services exchange streams in: round trip, refusal of malformed
batches with a reason, and which subscriptions travel in batches."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from orthosis.errors import InvalidInputError
from orthosis.wire import keys
from orthosis.wire.messages import encode
from orthosis.wire.tick_batches import (
    BATCH_FORMAT,
    STREAM_OF_TOPIC,
    BatchItem,
    decode_batch,
    encode_batch,
    topics_of_stream,
)
from orthosis_services.bus.typed_subscriber import stream_of_subscription
from orthosis_services.gateway.round_flush import EachDeviceFlush, RoundFlush
from tests.message_builders import intent_message

devices = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)
# JSON as our encoder writes it: no raw newline (control characters are escaped).
payloads = st.binary(max_size=200).filter(lambda b: b"\n" not in b)
items = st.builds(BatchItem, devices, st.sampled_from(sorted(STREAM_OF_TOPIC)), payloads)


@given(st.lists(items, max_size=40))
def test_a_batch_decodes_to_its_items_in_order(batch: list[BatchItem]) -> None:
    assert decode_batch(encode_batch(batch)) == batch


def test_a_batch_carries_the_messages_bytes_unchanged() -> None:
    payload = encode(intent_message(7))
    (item,) = decode_batch(encode_batch([BatchItem("d1", "intent", payload)]))
    assert item.payload == payload


@pytest.mark.parametrize(
    ("payload", "fault"),
    [
        (b"", "first line"),
        (b"orthosis-batch/2\nd1\tintent\t{}", "first line"),
        (b'{"device": "d1"}', "first line"),
        (BATCH_FORMAT + b"\nd1 intent {}", "line 2"),
        (BATCH_FORMAT + b"\nd1\tintent\t{}\n\tintent\t{}", "line 3"),
        (BATCH_FORMAT + b"\n\xff\tintent\t{}", "ASCII"),
    ],
)
def test_a_malformed_batch_is_refused_naming_the_fault(payload: bytes, fault: str) -> None:
    with pytest.raises(InvalidInputError, match=fault):
        decode_batch(payload)


def test_a_payload_with_a_newline_cannot_be_batched() -> None:
    with pytest.raises(ValueError, match="newline"):
        encode_batch([BatchItem("d1", "intent", b"{\n}")])


def test_every_stream_has_topics_and_every_stream_topic_a_stream() -> None:
    streams = set(STREAM_OF_TOPIC.values())
    assert all(topics_of_stream(stream) for stream in streams)
    assert sorted(t for s in streams for t in topics_of_stream(s)) == sorted(STREAM_OF_TOPIC)


@pytest.mark.parametrize(
    ("key", "stream"),
    [
        (keys.features("d1"), "features"),
        (keys.sensors("d1"), "sensors"),
        ("orthosis/*/intent", "intent"),
        (keys.motor_command("d1"), "motor"),
        (keys.events("d1"), None),
        (keys.override("d1"), None),
        (keys.model("d1"), None),
        (keys.batches("intent"), None),
    ],
)
def test_a_subscription_to_a_stream_topic_travels_in_its_stream(
    key: str, stream: str | None
) -> None:
    assert stream_of_subscription(key) == stream


def test_a_subscription_across_streams_is_refused() -> None:
    with pytest.raises(ValueError, match="several streams"):
        stream_of_subscription(keys.everything("d1"))


class CountingSink:
    def __init__(self) -> None:
        self.flushes = 0

    def flush(self) -> None:
        self.flushes += 1


def test_devices_in_step_send_one_batch_per_tick() -> None:
    sink = CountingSink()
    flush = RoundFlush(sink, ["a", "b", "c"])  # type: ignore[arg-type]  # only flush is used
    for _tick in range(5):
        for device in ("a", "b", "c"):
            flush.tick_done(device)
    assert sink.flushes == 5


def test_a_device_is_not_held_back_by_a_peer_for_more_than_a_tick() -> None:
    sink = CountingSink()
    flush = RoundFlush(sink, ["a", "b"])  # type: ignore[arg-type]
    flush.tick_done("a")
    assert sink.flushes == 0  # b's tick is due any moment
    flush.tick_done("a")  # b is late by a whole tick: a's ticks go without it
    assert sink.flushes == 1
    flush.finished("b")  # b's source ended: a no longer waits for it
    flush.tick_done("a")
    assert sink.flushes == 3


def test_a_live_source_sends_each_reading_at_once_a_recording_each_tick() -> None:
    live, recorded = CountingSink(), CountingSink()
    live_flush = EachDeviceFlush(live, every_reading=True)  # type: ignore[arg-type]
    recorded_flush = EachDeviceFlush(recorded, every_reading=False)  # type: ignore[arg-type]
    for flush in (live_flush, recorded_flush):
        for _reading in range(3):  # e.g. an EMG frame, then the encoder and the IMU
            flush.reading_done("a")
        flush.tick_done("a")
    assert (live.flushes, recorded.flushes) == (4, 1)
