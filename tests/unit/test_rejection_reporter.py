"""Rejection reporting: invalid payloads get a reason that names what was wrong; every
rejection is counted, while events about them are rate limited."""

from __future__ import annotations

from orthosis.wire.messages import Event, IntentMessage, encode
from orthosis_services import bus
from tests.message_builders import intent_message


class FakeClock:
    def __init__(self) -> None:
        self.now_ns = 0

    def __call__(self) -> int:
        return self.now_ns


def test_invalid_reasons_name_what_was_wrong() -> None:
    good = encode(intent_message(1))
    cases = {
        b"\xff\xfe": "not_json",
        b"[1, 2]": "not_json",
        good.replace(b"0.8", b"NaN"): "non_finite",
        good.replace(b"[0.1,0.8,0.1]", b"[0.1]"): "wrong_length",
        good.replace(b'"seq":1,', b""): "missing_field",
        good.replace(b'"seq":1,', b'"seq":1,"x":0,'): "unknown_field",
        good.replace(b'"schema_version":1', b'"schema_version":2'): "wrong_schema_version",
        good.replace(b'"intent":1', b'"intent":9'): "invalid_value",
    }
    for payload, reason in cases.items():
        assert bus.rejections.invalid_reason(IntentMessage, payload) == reason, payload


def test_reporter_counts_everything_but_rate_limits_events() -> None:
    clock, events = FakeClock(), list[Event]()
    reporter = bus.RejectionReporter("svc", events.append, min_interval_s=1.0, clock_ns=clock)
    for _ in range(10):
        reporter.reject("d1", "intent", "not_json", "bad")
    reporter.reject("d1", "intent", "non_finite", "nan")  # another reason: its own event
    assert reporter.counter.total(device="d1", reason="not_json") == 10
    assert reporter.counter.total(device="d1") == 11
    assert [(e.details["reason"], e.details["count"]) for e in events] == [
        ("not_json", 1),
        ("non_finite", 1),
    ]
    reporter.flush()
    assert len(events) == 2  # the interval has not passed yet
    clock.now_ns = 1_000_000_000
    reporter.flush()
    summary = events[-1]
    assert summary.details == {
        "topic": "intent",
        "reason": "not_json",
        "count": 10,
        "suppressed": 8,
    }
    assert "8 more like it suppressed" in summary.text
    reporter.flush()
    assert len(events) == 3  # nothing more to report


def test_reporter_without_a_device_counts_and_logs_only() -> None:
    events = list[Event]()
    reporter = bus.RejectionReporter("svc", events.append)
    reporter.reject(None, "intent", "unknown_device", "bad key")
    assert reporter.counter.snapshot() == {bus.RejectionKey("?", "intent", "unknown_device"): 1}
    assert events == []
