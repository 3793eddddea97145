"""The model a model-running service (inference, oracle) holds for one device, served on
``keys.model(device)`` so that others can ask what it runs, and the order configs apply in."""

from __future__ import annotations

import zenoh

from orthosis.model.model_file import Model
from orthosis.model.model_lineage import announcement_of
from orthosis.wire.messages import DeviceConfig, ModelAnnouncement
from orthosis_services.bus.errors import InputRejectedError
from orthosis_services.bus.model_source import ModelQueryable


class ServedModel:
    """``model`` is the one in force; ``replace`` switches it and what the queryable answers."""

    def __init__(self, session: zenoh.Session, device: str, model: Model) -> None:
        self.model = model
        self._queryable = ModelQueryable(session, device, announcement_of(model, device))

    @property
    def version(self) -> int:
        return self.model.version

    def replace(self, model: Model, announcement: ModelAnnouncement) -> None:
        self.model = model
        self._queryable.update(announcement)

    def close(self) -> None:
        self._queryable.close()


def loaded_text(version: int, *, resumed: bool) -> str:
    """The ``model_loaded`` event's account of where the running model came from."""
    source = "the keys.model queryable" if resumed else "the model file"
    return f"running model version {version} from {source}"


def is_newer_config(config: DeviceConfig, applied_version: int) -> bool:
    """Whether ``config`` is newer than the applied one (the same again, e.g. a query reply and
    a put of it, is not); ``InputRejectedError`` (``stale_config_version``) if older."""
    if config.config_version < applied_version:
        raise InputRejectedError(
            "stale_config_version",
            f"config_version {config.config_version} is older than the applied {applied_version}",
        )
    return config.config_version > applied_version
