"""What a model-running service (inference, oracle) holds for each device: the model in force,
served on ``keys.model(device)`` so that others can ask what it runs, followed through the
device's announcements; and the order configs apply in."""

from __future__ import annotations

from abc import ABC, abstractmethod

from orthosis.model.model_file import Model
from orthosis.model.model_lineage import ModelSwitch, announcement_of, decide
from orthosis.wire.messages import DeviceConfig, ModelAnnouncement
from orthosis_services.bus.device_runner import DeviceContext
from orthosis_services.bus.errors import InputRejectedError
from orthosis_services.bus.model_follower import Origin, switch_of
from orthosis_services.bus.model_source import ModelQueryable
from orthosis_services.bus.typed_subscriber import Received


class ModelDevice(ABC):
    """One device of a model-running service. Subclasses say what a switch of model changes
    (``switched``) and what they tell of it (``on_model``)."""

    def __init__(self, context: DeviceContext, device: str, model: Model) -> None:
        self.device = device
        self.events = context.events(device)
        self._model = model
        self._queryable = ModelQueryable(context.session, device, announcement_of(model, device))
        self.follower = context.follow_model(device, self.on_model)

    @property
    def model(self) -> Model:
        return self._model

    @property
    def adapt(self) -> bool:
        return self._model.document.algorithm.adapt

    @abstractmethod
    def on_model(self, received: Received[ModelAnnouncement], origin: Origin) -> None:
        """An announcement or query reply on ``keys.model(device)``; see ``take``."""

    @abstractmethod
    def switched(self, switch: ModelSwitch) -> None:
        """Bring the device's state to ``switch.model``, before it is in force."""

    def take(self, announcement: ModelAnnouncement) -> ModelSwitch | None:
        """Switch to the announced model if it is newer and may follow ours (None: ignored,
        ``InputRejectedError``: refused)."""
        switch = switch_of(decide(self._model, announcement))
        if switch is not None:
            self.switch_to(switch, announcement)
        return switch

    def switch_to(self, switch: ModelSwitch, announcement: ModelAnnouncement) -> None:
        self.switched(switch)
        self.serve(switch.model, announcement)

    def serve(self, model: Model, announcement: ModelAnnouncement) -> None:
        """Put ``model`` in force and answer queries with ``announcement``."""
        self._model = model
        self._queryable.update(announcement)

    def loaded_note(self) -> str:
        """What the ``model_loaded`` event adds to where the model came from."""
        return ""

    def resume(self, *, attempts: int) -> None:
        """Prefer the newest compatible model another service announces over the file's."""
        newest = self.follower.resume(self._model, attempts=attempts)
        if newest is not None:
            self.switch_to(*newest)
        source = "the keys.model queryable" if newest is not None else "the model file"
        self.events.event(
            "model_loaded",
            "info",
            f"running model version {self._model.version} from {source}{self.loaded_note()}",
            model_version=self._model.version,
            source="queryable" if newest is not None else "file",
            adapt=self.adapt,
        )

    def close(self) -> None:
        self._queryable.close()


def is_newer_config(config: DeviceConfig, applied_version: int) -> bool:
    """Whether ``config`` is newer than the applied one (the same again, e.g. a query reply and
    a put of it, is not); ``InputRejectedError`` (``stale_config_version``) if older."""
    if config.config_version < applied_version:
        raise InputRejectedError(
            "stale_config_version",
            f"config_version {config.config_version} is older than the applied {applied_version}",
        )
    return config.config_version > applied_version
