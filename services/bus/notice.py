"""What a service tells its operators, as one ``Notice`` type that pure logic returns and one
``DeviceEvents`` that logs it and publishes it as an ``Event`` on ``keys.events(device)``."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from orthosis.wire.messages import Event, Severity


@dataclass(frozen=True)
class Notice:
    """An event before it has a device, a service and a wall time; ``sensor_time_ns`` is the
    sensor time it concerns, if any."""

    kind: str
    severity: Severity
    text: str
    details: Mapping[str, Any] = field(default_factory=dict)
    sensor_time_ns: int | None = None


class DeviceEvents:
    """The events of one device of one service: each is logged, then published through
    ``publish_event`` (which never raises)."""

    def __init__(self, service: str, device: str, publish_event: Callable[[Event], None]) -> None:
        self.service = service
        self.device = device
        self._publish_event = publish_event
        self._logger = logging.getLogger(f"orthosis_services.{service}")

    def publish(self, notice: Notice) -> None:
        log = self._logger.info if notice.severity == "info" else self._logger.warning
        log("%s: %s: %s", self.device, notice.kind, notice.text)
        self._publish_event(
            Event(
                device=self.device,
                service=self.service,
                kind=notice.kind,
                severity=notice.severity,
                text=notice.text,
                wall_time_ns=time.time_ns(),
                sensor_time_ns=notice.sensor_time_ns,
                details=dict(notice.details),
            )
        )

    def event(
        self,
        kind: str,
        severity: Severity,
        text: str,
        *,
        sensor_time_ns: int | None = None,
        **details: Any,
    ) -> None:
        """``publish`` of a notice given by its parts."""
        self.publish(Notice(kind, severity, text, details, sensor_time_ns))
