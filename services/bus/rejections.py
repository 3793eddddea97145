"""Counting, logging and reporting rejected input without letting a flood of it flood the bus.

Pure logic (no Zenoh): events leave through the ``publish_event`` sink the caller supplies.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from pydantic import ValidationError

from orthosis.wire.messages import Event, Message

logger = logging.getLogger(__name__)

# Pydantic error types grouped into the few reasons an operator can act on.
_REASON_OF_ERROR_TYPE = {
    "json_invalid": "not_json",
    "json_type": "not_json",
    "model_type": "not_json",
    "finite_number": "non_finite",
    "too_short": "wrong_length",
    "too_long": "wrong_length",
    "missing": "missing_field",
    "extra_forbidden": "unknown_field",
    "literal_error": "wrong_schema_version",
}


def invalid_reason(schema: type[Message], payload: bytes) -> str:
    """The rejection reason of a payload that ``orthosis.wire.messages.decode`` refused.

    Only called on the failure path, so validating a second time costs nothing in normal flow.
    """
    try:
        schema.model_validate_json(payload)
    except ValidationError as error:
        first = error.errors()[0]
        if first["type"] == "literal_error" and first["loc"] != ("schema_version",):
            return "invalid_value"
        return _REASON_OF_ERROR_TYPE.get(first["type"], "invalid_value")
    return "invalid_value"


@dataclass(frozen=True, order=True)
class RejectionKey:
    device: str
    topic: str
    reason: str


class RejectionCounter:
    """Thread-safe counts of rejected messages per (device, topic, reason)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[RejectionKey, int] = {}

    def add(self, key: RejectionKey, n: int = 1) -> int:
        """Count ``n`` more rejections under ``key``; return the new total for ``key``."""
        with self._lock:
            total = self._counts.get(key, 0) + n
            self._counts[key] = total
            return total

    def total(
        self, *, device: str | None = None, topic: str | None = None, reason: str | None = None
    ) -> int:
        """Sum over the keys matching every given filter."""
        with self._lock:
            return sum(
                count
                for key, count in self._counts.items()
                if (device is None or key.device == device)
                and (topic is None or key.topic == topic)
                and (reason is None or key.reason == reason)
            )

    def snapshot(self) -> dict[RejectionKey, int]:
        with self._lock:
            return dict(self._counts)


@dataclass
class _Throttle:
    last_emitted_ns: int
    suppressed: int = 0
    last_text: str = ""
    last_sensor_time_ns: int | None = None


class RejectionReporter:
    """Counts every rejection; logs it and publishes an ``Event`` at most once per
    ``min_interval_s`` per (device, topic, reason), with the number suppressed in between.

    Call ``flush()`` periodically so suppressed counts are reported even after a flood stops.
    Not thread-safe except for the counter: use it from the service's worker thread.
    """

    def __init__(
        self,
        service: str,
        publish_event: Callable[[Event], None],
        *,
        min_interval_s: float = 1.0,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        wall_clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.service = service
        self.counter = RejectionCounter()
        self._publish_event = publish_event
        self._min_interval_ns = round(min_interval_s * 1e9)
        self._clock_ns = clock_ns
        self._wall_clock_ns = wall_clock_ns
        self._throttles: dict[RejectionKey, _Throttle] = {}

    def reject(
        self,
        device: str | None,
        topic: str,
        reason: str,
        text: str,
        *,
        sensor_time_ns: int | None = None,
        count: int = 1,
    ) -> None:
        """Record ``count`` rejected messages. ``device`` is None when even the key's device id
        was bad: they are then counted and logged under ``"?"`` but no event can be addressed."""
        key = RejectionKey(device or "?", topic, reason)
        total = self.counter.add(key, count)
        now = self._clock_ns()
        throttle = self._throttles.get(key)
        if throttle is not None and now - throttle.last_emitted_ns < self._min_interval_ns:
            throttle.suppressed += count
            throttle.last_text = text
            throttle.last_sensor_time_ns = sensor_time_ns
            return
        suppressed = (throttle.suppressed if throttle is not None else 0) + count - 1
        self._throttles[key] = _Throttle(last_emitted_ns=now)
        self._emit(key, device, text, total, suppressed, sensor_time_ns)

    def flush(self) -> None:
        """Report rejections suppressed by the rate limit whose interval has passed."""
        now = self._clock_ns()
        for key, throttle in self._throttles.items():
            if throttle.suppressed and now - throttle.last_emitted_ns >= self._min_interval_ns:
                device = None if key.device == "?" else key.device
                total = self.counter.total(device=key.device, topic=key.topic, reason=key.reason)
                self._emit(
                    key,
                    device,
                    throttle.last_text,
                    total,
                    throttle.suppressed - 1,  # the last one is the one described
                    throttle.last_sensor_time_ns,
                )
                self._throttles[key] = _Throttle(last_emitted_ns=now)

    def _emit(
        self,
        key: RejectionKey,
        device: str | None,
        text: str,
        total: int,
        suppressed: int,
        sensor_time_ns: int | None,
    ) -> None:
        more = f" ({suppressed} more like it suppressed)" if suppressed else ""
        logger.warning(
            "%s rejected %s message of device %s [%s, %d so far]: %s%s",
            self.service, key.topic, key.device, key.reason, total, text, more,
        )  # fmt: skip
        if device is None:
            return
        self._publish_event(
            Event(
                device=device,
                service=self.service,
                kind="rejected",
                severity="warning",
                text=f"rejected {key.topic} message: {text}{more}",
                wall_time_ns=self._wall_clock_ns(),
                sensor_time_ns=sensor_time_ns,
                details={
                    "topic": key.topic,
                    "reason": key.reason,
                    "count": total,
                    "suppressed": suppressed,
                },
            )
        )
