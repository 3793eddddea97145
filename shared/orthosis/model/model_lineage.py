"""What an announced model means to a service that runs one: ignored (not newer), rejected
(invalid, or of another lineage), or a switch — the same lineage or a recalibration — and the
motor bridge's narrower rule of which model versions its intents may name.

A model a service may switch to must belong to the lineage of the one it runs (same method,
features, standardisation and subsets): an oracle update changes only the learners'
statistics. The one exception is a recalibration (``is_recalibration``): a model trained
afresh for the same method and features, with its own training record, which a service
switches to between ticks with fresh state. Versions only ever move forward: an older or
equal version is a lagging queryable or our own announcement coming back.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from dataclasses import dataclass
from enum import Enum

from orthosis.errors import InvalidInputError, ModelFormatError
from orthosis.model.model_file import Model, model_from_dict
from orthosis.wire.messages import ModelAnnouncement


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
    """Why ``candidate`` cannot replace ``running`` as the same lineage, or None if it can."""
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


class IgnoreReason(Enum):
    SAME_VERSION = "same_version"  # our own announcement, or a query reply of what we run
    OLDER_VERSION = "older_version"  # a lagging queryable


class RejectReason(Enum):
    INVALID_MODEL = "invalid_model"
    INCOMPATIBLE_MODEL = "incompatible_model"


@dataclass(frozen=True)
class Ignored:
    """An announcement that changes nothing."""

    reason: IgnoreReason
    model_version: int


@dataclass(frozen=True)
class Rejected:
    """An announcement that must not be taken up; ``candidate`` is its model when it was valid
    (a service may word the refusal in its own terms, e.g. by the feature names)."""

    reason: RejectReason
    text: str
    candidate: Model | None = None


@dataclass(frozen=True)
class ModelSwitch:
    """A newer announced model that may replace the running one between ticks;
    ``recalibration``: a new lineage (fresh filters and pools), else the same lineage."""

    model: Model
    recalibration: bool


ModelDecision = Ignored | Rejected | ModelSwitch


def decide(running: Model, announcement: ModelAnnouncement) -> ModelDecision:
    """What ``announcement`` means to a service running ``running``."""
    if announcement.model_version <= running.version:
        same = announcement.model_version == running.version
        ignored = IgnoreReason.SAME_VERSION if same else IgnoreReason.OLDER_VERSION
        return Ignored(ignored, announcement.model_version)
    try:
        model = model_of(announcement)
    except InvalidInputError as error:
        return Rejected(RejectReason.INVALID_MODEL, str(error))
    reason = incompatibility(running, model)
    if reason is None:
        return ModelSwitch(model, recalibration=False)
    if is_recalibration(running, model):
        return ModelSwitch(model, recalibration=True)
    text = f"model version {model.version}: {reason}"
    return Rejected(RejectReason.INCOMPATIBLE_MODEL, text, model)


def newest_versions(
    announcements: Iterable[ModelAnnouncement], count: int
) -> list[ModelAnnouncement]:
    """One announcement per version, of the ``count`` newest versions, oldest first."""
    by_version = {a.model_version: a for a in announcements}
    return [by_version[v] for v in sorted(by_version)[-count:]]


class AcceptedModelVersions:
    """Which model versions an intent may name: the current and the previous one.

    The previous one stays accepted because inference adopts an update between ticks, so
    intents of the old model may still arrive just after the announcement. Announcements are
    taken in the order they arrive (the announcer is the authority); a version a queryable
    reports only if it is newer than the current one, because a reply may be older than an
    announcement handled meanwhile. The version documents are not looked at: what moves the
    motor is the intent, and which model made it matters only to keep services in step.
    """

    def __init__(self, current: int | None = None) -> None:
        self.current = current
        self.previous: int | None = None

    @property
    def accepted(self) -> frozenset[int]:
        return frozenset(v for v in (self.current, self.previous) if v is not None)

    def is_next(self, model_version: int) -> bool:
        """Whether ``model_version`` is the one right after the current one."""
        return self.current is not None and model_version == self.current + 1

    def announced(self, model_version: int) -> bool:
        """An announced version becomes the current one; whether anything changed."""
        if model_version == self.current:
            return False
        self.previous, self.current = self.current, model_version
        return True

    def reported(self, model_version: int) -> bool:
        """A version a queryable reports as current: taken only if newer than the current."""
        if self.current is not None and model_version <= self.current:
            return False
        return self.announced(model_version)
