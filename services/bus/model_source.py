"""Where a service's current model comes from and how it serves it: building and checking
``ModelAnnouncement``s, the start-up query for a newer model than the file's, a background
re-query, and the queryable that answers ``keys.model(device)`` with the current model.

Inference and oracle both hold the model of each device they serve. A model they may switch to
must belong to the same lineage as the one they run (same method, features, standardisation
and subsets): an oracle update changes only the learners' statistics. The one exception is a
recalibration (``is_recalibration``): a model trained afresh for the same method and features,
with its own training record, which they switch to between ticks with fresh state.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import zenoh

from orthosis.errors import InvalidInputError, ModelFormatError
from orthosis.model.model_file import Model, load_model, model_from_dict
from orthosis.wire import keys
from orthosis.wire.messages import ModelAnnouncement, decode, encode
from orthosis_services.bus.entities import undeclare_quietly
from orthosis_services.bus.errors import InputRejectedError
from orthosis_services.bus.typed_subscriber import Subscription

logger = logging.getLogger(__name__)

_JSON = zenoh.Encoding.APPLICATION_JSON


def announcement_of(
    model: Model, device: str, *, tick: int = 0, sensor_time_ns: int = 0
) -> ModelAnnouncement:
    """The announcement of ``model`` for ``device``; ``tick`` is the tick after which it was
    made (0 for a model that no tick produced, e.g. one loaded from a file)."""
    return ModelAnnouncement(
        device=device,
        model_version=model.version,
        oracle_updates=model.document.oracle_updates,
        sensor_time_ns=sensor_time_ns,
        tick=tick,
        model=model.document.model_dump(mode="json"),
    )


def model_fingerprint(model: Model) -> str:
    """SHA-256 of the model document's canonical JSON: the same for the same model however it
    travelled, so that a deployer can tell which of two models of one version was adopted
    (inference names it in its ``model_adopted`` event)."""
    canonical = json.dumps(
        model.document.model_dump(mode="json"), sort_keys=True, separators=(",", ":")
    )
    return hashlib.sha256(canonical.encode()).hexdigest()


def model_of(announcement: ModelAnnouncement) -> Model:
    """The validated model an announcement carries; ``InvalidInputError`` naming the fault."""
    try:
        model = model_from_dict(announcement.model)
    except ModelFormatError as error:
        raise InvalidInputError(f"announced model is invalid: {error}") from None
    if model.version != announcement.model_version:
        raise InvalidInputError(
            f"announcement says model_version {announcement.model_version}, "
            f"its model document says {model.version}"
        )
    return model


def incompatibility(running: Model, candidate: Model) -> str | None:
    """Why ``candidate`` cannot replace ``running`` between ticks, or None if it can."""
    mine, theirs = running.document, candidate.document
    if theirs.method != mine.method:
        return f"method {theirs.method!r} differs from the running {mine.method!r}"
    if theirs.feature_names != mine.feature_names:
        return f"feature names {theirs.feature_names} differ from the running {mine.feature_names}"
    if theirs.standardiser != mine.standardiser:
        return "its standardisation statistics differ from the running model's"
    if candidate.ensemble.subsets != running.ensemble.subsets:
        return (
            f"feature subsets {candidate.ensemble.subsets} differ from the running "
            f"{running.ensemble.subsets}"
        )
    return None


def is_recalibration(running: Model, candidate: Model) -> bool:
    """Whether ``candidate`` was trained afresh (a calibration) for the method and features of
    ``running``: its training record differs, so its standardisation and ensemble start a new
    lineage. An oracle update or a snapshot of the same lineage keeps the training record."""
    mine, theirs = running.document, candidate.document
    return (
        theirs.method == mine.method
        and theirs.feature_names == mine.feature_names
        and theirs.training != mine.training
    )


@dataclass(frozen=True)
class ModelSwitch:
    """A newer announced model that may replace the running one between ticks;
    ``recalibration``: a new lineage (fresh filters and pools), else the same lineage."""

    model: Model
    recalibration: bool


def model_switch(running: Model, announcement: ModelAnnouncement) -> ModelSwitch | None:
    """What an announcement means to a service running ``running``: None for its own or an
    older version; ``InputRejectedError`` (``invalid_model``, ``incompatible_model``) for one it
    must not take up; else the switch."""
    if announcement.model_version <= running.version:
        return None
    try:
        model = model_of(announcement)
    except InvalidInputError as error:
        raise InputRejectedError("invalid_model", str(error)) from None
    reason = incompatibility(running, model)
    if reason is None:
        return ModelSwitch(model, recalibration=False)
    if is_recalibration(running, model):
        return ModelSwitch(model, recalibration=True)
    raise InputRejectedError("incompatible_model", f"model version {model.version}: {reason}")


def fetch_announcements(
    session: zenoh.Session,
    device: str,
    *,
    stop: threading.Event,
    attempts: int,
    timeout_s: float = 1.0,
    retry_interval_s: float = 0.2,
) -> list[ModelAnnouncement]:
    """Ask every other queryable of ``keys.model(device)`` for its current model, retrying
    (a ``get`` right after start-up can return nothing, zenoh#2516) until some reply arrives.

    Malformed replies are logged and skipped. Every queryable is asked and no reply is merged
    away (``ConsolidationMode.NONE``): inference and oracle may hold different versions, and
    the caller wants the newest. Our own queryable is never asked (``Locality.REMOTE``).
    """
    selector = keys.model(device)
    for attempt in range(1, attempts + 1):
        replies = list(_replies(session, selector, timeout_s))
        announcements = []
        for payload in replies:
            try:
                announcements.append(decode(ModelAnnouncement, payload))
            except InvalidInputError as error:
                logger.warning("query %s: ignoring a malformed reply: %s", selector, error)
        if replies:
            return [a for a in announcements if a.device == device]
        if attempt < attempts and stop.wait(retry_interval_s):
            break
    logger.info("query %s: no reply after %d attempt(s)", selector, attempts)
    return []


def _replies(session: zenoh.Session, selector: str, timeout_s: float) -> Iterator[bytes]:
    try:
        for reply in session.get(
            selector,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            allowed_destination=zenoh.Locality.REMOTE,
            timeout=timeout_s,
        ):
            if reply.ok is not None:
                yield reply.ok.payload.to_bytes()
            elif reply.err is not None:
                logger.warning("query %s: error reply %s", selector, reply.err.payload)
    except zenoh.ZError as error:
        logger.info("query %s failed: %s", selector, error)


def start_model_query(
    session: zenoh.Session,
    device: str,
    models: Subscription[ModelAnnouncement],
    *,
    stop: threading.Event,
    attempts: int = 3,
) -> threading.Thread:
    """In a background thread, fetch the current model of ``device`` from the other services and
    offer each reply to ``models`` (so the worker validates and adopts it like an
    announcement). For a service that learns mid-run that a newer model exists."""

    def run() -> None:
        for announcement in fetch_announcements(session, device, stop=stop, attempts=attempts):
            models.offer(keys.model(device), encode(announcement))

    thread = threading.Thread(target=run, name=f"model query {device}", daemon=True)
    thread.start()
    return thread


class ModelQueryable:
    """Answers queries on ``keys.model(device)`` with the current model's announcement, from a
    thread of its own (never a Zenoh callback). ``update`` is safe from any thread."""

    def __init__(self, session: zenoh.Session, device: str, current: ModelAnnouncement) -> None:
        self.device = device
        self.key = keys.model(device)
        self._lock = threading.Lock()
        self._payload = encode(current)
        self._queryable = session.declare_queryable(self.key, zenoh.handlers.FifoChannel(64))
        self._thread = threading.Thread(target=self._serve, name=f"serve {self.key}", daemon=True)
        self._thread.start()

    def update(self, current: ModelAnnouncement) -> None:
        payload = encode(current)  # encoded once per model, not once per query
        with self._lock:
            self._payload = payload

    def _serve(self) -> None:
        try:
            for query in self._queryable.handler:
                # Leaving the block finalises the query: the querier need not wait its timeout.
                with query:
                    with self._lock:
                        payload = self._payload
                    try:
                        # No QoS arguments: zenoh 1.10 deprecates and ignores them on replies.
                        query.reply(self.key, payload, encoding=_JSON)
                    except zenoh.ZError as error:
                        logger.warning("could not answer a query on %s: %s", self.key, error)
        except zenoh.ZError:
            pass  # "channel is empty and closed": the queryable was undeclared.

    def close(self, timeout_s: float = 5.0) -> None:
        undeclare_quietly(self._queryable)
        self._thread.join(timeout_s)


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


def newest_announced_model(
    session: zenoh.Session,
    device: str,
    running: Model,
    *,
    stop: threading.Event,
    attempts: int,
) -> tuple[ModelSwitch, ModelAnnouncement] | None:
    """The newest model the other services of ``device`` announce that is newer than and
    compatible with ``running`` or a recalibration of it (a restarted service resumes from
    it), or None. Replies that
    are invalid or of another lineage are logged and passed over."""
    best: tuple[ModelSwitch, ModelAnnouncement] | None = None
    for announcement in fetch_announcements(session, device, stop=stop, attempts=attempts):
        if best is not None and announcement.model_version <= best[0].model.version:
            continue
        try:
            switch = model_switch(running, announcement)
        except InputRejectedError as error:
            logger.warning("%s: ignoring an announced model: %s", device, error)
            continue
        if switch is not None:
            best = (switch, announcement)
    return best
