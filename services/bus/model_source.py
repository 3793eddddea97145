"""Where a service's model comes from and how it serves it: the model files of the devices
it serves (settings helpers) and the queryable that answers ``keys.model(device)`` with the
current model. What an announced model means is ``orthosis.model.model_lineage``'s business;
following a device's announcements is ``model_follower``'s.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from pathlib import Path

import zenoh

from orthosis.model.model_file import Model, load_model
from orthosis.wire import keys
from orthosis.wire.messages import ModelAnnouncement, encode
from orthosis_services.bus.channel_pump import ChannelPump

logger = logging.getLogger(__name__)

_JSON = zenoh.Encoding.APPLICATION_JSON


class ModelQueryable:
    """Answers queries on ``keys.model(device)`` with the current model's announcement, from a
    thread of its own (never a Zenoh callback). ``update`` is safe from any thread."""

    def __init__(self, session: zenoh.Session, device: str, current: ModelAnnouncement) -> None:
        self.device = device
        self.key = keys.model(device)
        self._lock = threading.Lock()
        self._payload = encode(current)
        self._pump = ChannelPump(
            session.declare_queryable(self.key, zenoh.handlers.FifoChannel(64)),
            self._answer,
            name=f"serve {self.key}",
        )

    def update(self, current: ModelAnnouncement) -> None:
        payload = encode(current)  # encoded once per model, not once per query
        with self._lock:
            self._payload = payload

    def _answer(self, query: zenoh.Query) -> None:
        # Leaving the block finalises the query: the querier need not wait its timeout.
        with query:
            with self._lock:
                payload = self._payload
            try:
                # No QoS arguments: zenoh 1.10 deprecates and ignores them on replies.
                query.reply(self.key, payload, encoding=_JSON)
            except zenoh.ZError as error:
                logger.warning("could not answer a query on %s: %s", self.key, error)

    def close(self, timeout_s: float = 5.0) -> None:
        self._pump.close(timeout_s)


def parse_device_models(value: object) -> object:
    """Settings helper: ``"d1=a.json,d2=b.json"`` or ``["d1=a.json", ...]`` →
    ``{"d1": "a.json", ...}``; anything else is left for pydantic to judge."""
    if isinstance(value, str):
        value = [part for part in value.split(",") if part.strip()]
    if not isinstance(value, list):
        return value
    parsed: dict[str, str] = {}
    for item in value:
        device, separator, path = str(item).partition("=")
        if not separator or not device.strip() or not path.strip():
            raise ValueError(f"device model {item!r} is not of the form DEVICE=PATH")
        parsed[keys.check_device_id(device.strip())] = path.strip()
    return parsed


def check_model_paths(
    devices: list[str], model: Path | None, device_models: Mapping[str, Path]
) -> None:
    """Settings helper: every served device has a model file, and only served devices do."""
    unknown = sorted(set(device_models) - set(devices))
    if unknown:
        raise ValueError(f"device models given for devices not served: {unknown}")
    without = [device for device in devices if device not in device_models]
    if without and model is None:
        raise ValueError(f"no model for device(s) {without}: give --model or --device-model")


def model_path(device: str, model: Path | None, device_models: Mapping[str, Path]) -> Path:
    """The model file of ``device``: its own if given, else the common one."""
    path = device_models.get(device, model)
    if path is None:
        raise ValueError(f"no model file for device {device!r}")
    return path


def load_device_models(
    devices: list[str], model: Path | None, device_models: Mapping[str, Path]
) -> dict[str, Model]:
    """Load each device's model file (a file shared by devices is read once); raises
    ``ModelFormatError`` naming the file and the fault."""
    loaded: dict[Path, Model] = {}
    models = {}
    for device in devices:
        path = model_path(device, model, device_models)
        if path not in loaded:
            loaded[path] = load_model(path)
        models[device] = loaded[path]
    return models
