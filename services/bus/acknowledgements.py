"""Publishing a service's ``Acknowledgement``s: for each config or model of a device it
received, whether it applied or rejected it, on the reliable ``keys.acknowledgement`` topic."""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable
from typing import Any

import zenoh

from orthosis.model.model_file import Model
from orthosis.model.model_lineage import model_fingerprint
from orthosis.wire import keys
from orthosis.wire.messages import (
    AcknowledgedConfig,
    AcknowledgedModel,
    Acknowledgement,
    DeviceConfig,
    ModelAnnouncement,
)
from orthosis_services.bus.errors import InputRejectedError
from orthosis_services.bus.publisher import Delivery, TypedPublisher

logger = logging.getLogger(__name__)


def document_fingerprint(document: dict[str, Any]) -> str:
    """SHA-256 of a model document's canonical JSON, as ``model_fingerprint`` computes it for
    a loaded model: a rejected announcement, whose model may not even load, is named by the
    same fingerprint its deployer computed."""
    canonical = json.dumps(document, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


class AcknowledgementPublisher:
    """Acknowledges the configs and models ``service`` receives for one device. Never raises:
    an acknowledgement that cannot be sent (the session closing) is logged."""

    def __init__(
        self,
        session: zenoh.Session,
        service: str,
        device: str,
        *,
        wall_clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.service = service
        self.device = device
        self._wall_clock_ns = wall_clock_ns
        self._publisher = TypedPublisher(
            session, keys.acknowledgement(device), Acknowledgement, Delivery.ACKNOWLEDGEMENT
        )

    def config_applied(self, config: DeviceConfig) -> None:
        self._send(
            AcknowledgedConfig(config_version=config.config_version),
            f"config version {config.config_version} in force from the next tick",
        )

    def config_rejected(self, config: DeviceConfig, rejected: InputRejectedError) -> None:
        subject = AcknowledgedConfig(config_version=config.config_version)
        self._send(subject, rejected.text, rejected.reason)

    def model_adopted(self, model: Model) -> None:
        self._send(
            AcknowledgedModel(model_version=model.version, fingerprint=model_fingerprint(model)),
            f"model version {model.version} in force from the next tick",
        )

    def model_rejected(self, announcement: ModelAnnouncement, rejected: InputRejectedError) -> None:
        subject = AcknowledgedModel(
            model_version=announcement.model_version,
            fingerprint=document_fingerprint(announcement.model),
        )
        self._send(subject, rejected.text, rejected.reason)

    def close(self) -> None:
        self._publisher.close()

    def _send(
        self,
        subject: AcknowledgedConfig | AcknowledgedModel,
        text: str,
        reason: str | None = None,
    ) -> None:
        acknowledgement = Acknowledgement(
            device=self.device,
            service=self.service,
            subject=subject,
            outcome="applied" if reason is None else "rejected",
            reason=reason,
            text=text,
            wall_time_ns=self._wall_clock_ns(),
        )
        try:
            self._publisher.put(acknowledgement)
        except zenoh.ZError as error:
            logger.error(
                "%s: could not acknowledge %s (%s): %s",
                self.device, subject, acknowledgement.outcome, error,
            )  # fmt: skip
