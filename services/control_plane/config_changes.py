"""Changing a device's config: one change at a time per device (so versions strictly
increase and none is lost), stored and audited before it is published, answered only once
inference has confirmed the new version."""

from __future__ import annotations

import threading
from collections.abc import Callable

from orthosis.algorithm.algorithm_config import OracleSettings, Thresholds
from orthosis.errors import InvalidInputError
from orthosis.model.model_lineage import model_of
from orthosis.wire.messages import DeviceConfig
from orthosis_services.control_plane.api_models import ConfigApplied, ConfigView
from orthosis_services.control_plane.auth import Principal
from orthosis_services.control_plane.errors import (
    ChangeRejectedError,
    ModelUnavailableError,
    NotAcknowledgedError,
)
from orthosis_services.control_plane.pipeline_link import PipelineLink
from orthosis_services.control_plane.store import AuditEntry, Store


class ConfigChanges:
    """Reads and writes of device configs; safe from any thread."""

    def __init__(self, store: Store, link: PipelineLink, *, ack_timeout_s: float) -> None:
        self._store = store
        self._link = link
        self._ack_timeout_s = ack_timeout_s
        self._guard = threading.Lock()
        self._locks: dict[str, threading.Lock] = {}
        self._bases: dict[str, DeviceConfig] = {}

    def view(self, device: str) -> ConfigView:
        config = self.current(device)
        return ConfigView(
            config_version=config.config_version,
            applied_version=self._link.board.applied_version(device),
            thresholds=config.thresholds,
            oracle=config.oracle,
        )

    def current(self, device: str) -> DeviceConfig:
        """The stored config, or (version 0) the settings of the model the device runs."""
        stored = self._store.config(device)
        return stored if stored is not None else self._base(device)

    def set_thresholds(self, device: str, thresholds: Thresholds, who: Principal) -> ConfigApplied:
        return self._change(
            device, who, "set_thresholds", "thresholds",
            lambda config: config.model_copy(update={"thresholds": thresholds}),
        )  # fmt: skip

    def set_oracle(self, device: str, oracle: OracleSettings, who: Principal) -> ConfigApplied:
        return self._change(
            device, who, "set_oracle", "oracle",
            lambda config: config.model_copy(update={"oracle": oracle}),
        )  # fmt: skip

    def _change(
        self,
        device: str,
        who: Principal,
        action: str,
        part: str,
        update: Callable[[DeviceConfig], DeviceConfig],
    ) -> ConfigApplied:
        with self._lock_of(device):
            before = self.current(device)
            # Never below what inference already runs (e.g. after the database was replaced):
            # it refuses versions older than its own.
            applied = self._link.board.applied_version(device) or 0
            version = max(before.config_version, applied) + 1
            after = update(before).model_copy(update={"config_version": version})
            after = DeviceConfig.model_validate(after.model_dump())  # re-validate the whole
            self._store.save_config(
                after,
                AuditEntry(
                    who=who.name, role=who.role.value, device=device, action=action,
                    before=_part(before, part), after=_part(after, part),
                ),
            )  # fmt: skip
            try:
                self._link.publish_config(after, self._ack_timeout_s)
            except (NotAcknowledgedError, ChangeRejectedError) as error:
                # Stored (a starting inference will get it) but not confirmed: say so.
                self._store.audit(
                    AuditEntry(who.name, who.role.value, device, "config_unconfirmed",
                               {"config_version": version}, {"reason": str(error)})
                )  # fmt: skip
                raise
            confirmed = self._link.board.applied_version(device)
            return ConfigApplied(
                config_version=version,
                applied_version=version if confirmed is None else max(confirmed, version),
            )

    def _lock_of(self, device: str) -> threading.Lock:
        with self._guard:
            return self._locks.setdefault(device, threading.Lock())

    def _base(self, device: str) -> DeviceConfig:
        with self._guard:
            cached = self._bases.get(device)
        if cached is not None:
            return cached
        base = DeviceConfig(device=device, config_version=0)
        try:
            algorithm = model_of(self._link.current_announcement(device)).document.algorithm
            base = base.model_copy(
                update={"thresholds": algorithm.thresholds, "oracle": algorithm.oracle}
            )
        except (ModelUnavailableError, InvalidInputError):
            return base  # not cached: the model may be served later
        with self._guard:
            self._bases[device] = base
        return base


def _part(config: DeviceConfig, part: str) -> dict[str, object]:
    value = getattr(config, part)
    assert isinstance(value, Thresholds | OracleSettings)
    return {"config_version": config.config_version, part: value.model_dump()}
