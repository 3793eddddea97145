"""Typed message schemas, one per topic, JSON on the wire.

Every message carries ``schema_version`` and the device id; timestamps are integer
nanoseconds of *sensor* time (``*_time_ns``), sequence numbers count per source.
Field names carry units. ``decode`` turns bytes into a validated message or raises
``InvalidInputError`` naming what was wrong.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Annotated, Any, Literal, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from orthosis.algorithm.algorithm_config import OracleSettings, Thresholds
from orthosis.errors import InvalidInputError
from orthosis.intents import Intent, MotorCommand

SCHEMA_VERSION: Literal[1] = 1

INT64_MAX = 2**63 - 1

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
DeviceId = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")]
# At most int64: every consumer stores these as int64 (numpy) or uint64 (MCAP's times), and
# a sensor time of 2**64 on the bus made the recorder's MCAP writer fail (struct.error).
NonNegativeInt = Annotated[int, Field(ge=0, le=INT64_MAX)]


def _non_finite_at(value: Any, where: str) -> str | None:
    """The path of the first NaN or infinity in a JSON value, or None."""
    children: Iterable[tuple[object, Any]]
    if isinstance(value, float):
        return None if math.isfinite(value) else where
    if isinstance(value, dict):
        children = value.items()
    elif isinstance(value, list):
        children = enumerate(value)
    else:
        return None
    for key, child in children:
        found = _non_finite_at(child, f"{where}.{key}")
        if found is not None:
            return found
    return None


def _finite_on_the_wire(value: dict[str, Any], info: ValidationInfo) -> dict[str, Any]:
    # The wire is strict JSON (our encoder writes NaN and infinity as null), so a NaN,
    # Infinity or 1e400 in a decoded free-form object came from a faulty or hostile sender.
    # Only decoding refuses it: a service building an event in process must not crash on it.
    if info.mode == "json":
        found = _non_finite_at(value, "")
        if found is not None:
            raise PydanticCustomError(
                "finite_number",
                "Input should be a finite number (at {where})",
                {"where": found.removeprefix(".")},
            )
    return value


JsonObject = Annotated[dict[str, Any], AfterValidator(_finite_on_the_wire)]
"""A free-form JSON object (a model document, an event's details): any JSON but NaN/infinity."""


class Message(BaseModel):
    """Base of every wire message: frozen, no unknown fields, no NaN or infinity."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    schema_version: Literal[1] = SCHEMA_VERSION
    device: DeviceId


class SensorMessage(Message):
    seq: NonNegativeInt
    sensor_time_ns: NonNegativeInt


class EmgSample(SensorMessage):
    """One 8-channel Myo frame: raw EMG (int8 range, ~200 Hz) or pre-processed envelope (~50 Hz)."""

    kind: Literal["raw", "envelope"]
    emg: Annotated[list[FiniteFloat], Field(min_length=8, max_length=8)]


class JointAngleSample(SensorMessage):
    joint_angle_rad: FiniteFloat


class PressureSample(SensorMessage):
    pressure_n: FiniteFloat


class MotorPositionSample(SensorMessage):
    motor_position_counts: FiniteFloat


class LabelSample(SensorMessage):
    """Ground-truth intent during calibration and in recordings."""

    intent: Intent


class FeatureVector(SensorMessage):
    """Standardised feature vector of one 100 Hz tick (``seq`` is the tick index)."""

    feature_names: list[str]
    features: list[FiniteFloat]
    model_version: NonNegativeInt

    @field_validator("features")
    @classmethod
    def _not_empty(cls, value: list[float]) -> list[float]:
        if not value:
            raise ValueError("features is empty")
        return value


class LearnerOutputs(SensorMessage):
    """Per-learner median-filtered probabilities Φ̂ⁱ_T and entropies Eⁱ_T of one tick."""

    model_version: NonNegativeInt
    config_version: NonNegativeInt
    features: list[FiniteFloat]
    filtered_probabilities: list[Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]]
    entropies: list[FiniteFloat]


class IntentMessage(SensorMessage):
    """The ensemble's intent for one tick and what produced it."""

    intent: Intent
    ensemble_probabilities: Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
    model_version: NonNegativeInt
    config_version: NonNegativeInt
    oracle_updates: NonNegativeInt = 0


class OracleStatus(SensorMessage):
    """The oracle has processed tick ``seq``; ``model_version`` is its model after that tick.

    Inference waits for this before the next tick (bounded live, unbounded in lockstep), so a
    model update triggered at tick T is in force from tick T+1, exactly as offline.
    """

    model_version: NonNegativeInt
    pooled_samples: NonNegativeInt
    oracle_updates: NonNegativeInt


class MotorCommandMessage(SensorMessage):
    """``wall_time_ns``: the bridge's wall clock when it commanded the motor (absent from
    recordings made before it was added); how old the intent was when it moved the motor,
    which the command's arrival elsewhere no longer tells once it waited in a batch."""

    command: MotorCommand
    source: Literal["classifier", "override", "watchdog", "calibration"]
    model_version: NonNegativeInt | None = None
    wall_time_ns: NonNegativeInt | None = None


class MotorState(SensorMessage):
    """The bridge's view of the motor. ``connected`` False: the driver does not reach the
    motor (a serial port unplugged), so the position is the last known and may be stale."""

    position_counts: FiniteFloat
    velocity_counts_per_s: FiniteFloat
    command: MotorCommand
    holding: bool
    override_pressed: bool
    wall_time_ns: NonNegativeInt
    connected: bool = True


class Override(Message):
    """Emergency override: pressed → retract tendon (hand opens), released → extend. Two
    origins, each on its own key with its own ``seq``: the device's button and the therapists'
    override (``keys.override``, ``keys.therapist_override``)."""

    seq: NonNegativeInt
    pressed: bool
    wall_time_ns: NonNegativeInt


class DeviceConfig(Message):
    """Thresholds and oracle settings of one device; ``config_version`` only ever grows."""

    config_version: NonNegativeInt
    thresholds: Thresholds = Thresholds()
    oracle: OracleSettings = OracleSettings()


class ModelAnnouncement(Message):
    """A new model version, carrying the whole model document (see ``model_file``)."""

    model_version: NonNegativeInt
    oracle_updates: NonNegativeInt
    sensor_time_ns: NonNegativeInt
    tick: NonNegativeInt
    model: JsonObject


Severity = Literal["info", "warning", "error"]
"""How much an ``Event`` matters to an operator."""


class Event(Message):
    """Something an operator should know: a rejected message, a watchdog hold, an adaptation."""

    service: str
    kind: str
    severity: Severity
    text: str
    wall_time_ns: NonNegativeInt
    sensor_time_ns: NonNegativeInt | None = None
    details: JsonObject = Field(default_factory=dict)


class AcknowledgedConfig(BaseModel):
    """The config an ``Acknowledgement`` answers, by its version."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["config"] = "config"
    config_version: NonNegativeInt


class AcknowledgedModel(BaseModel):
    """The model an ``Acknowledgement`` answers: its version and its fingerprint (SHA-256 of
    the model document's canonical JSON), since two models can share a version."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["model"] = "model"
    model_version: NonNegativeInt
    fingerprint: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]


Outcome = Literal["applied", "rejected"]
"""What a service did with a config or model it received."""


class Acknowledgement(Message):
    """A service's answer to one config or model: ``applied`` (in force from its next tick)
    or ``rejected``, then with a ``reason`` (e.g. ``stale_config_version``). ``text`` says it
    for a person. Unlike an ``Event`` it travels reliably, so a deployer can wait for it."""

    service: str
    subject: Annotated[AcknowledgedConfig | AcknowledgedModel, Field(discriminator="kind")]
    outcome: Outcome
    reason: str | None = None
    text: str
    wall_time_ns: NonNegativeInt

    @model_validator(mode="after")
    def _reason_iff_rejected(self) -> Acknowledgement:
        if (self.outcome == "rejected") != bool(self.reason):
            raise ValueError(
                f"outcome {self.outcome!r} with reason {self.reason!r}: a rejection needs a "
                "reason, an application has none"
            )
        return self


# Calibration: cues of a running protocol and the protocol's motor commands.
class Cue(Message):
    """One step of a calibration protocol, given to the subject at ``sensor_time_ns`` (the
    runner's estimate of the device's sensor clock at the cue). ``label`` is Table I's label
    of the step; with ``motor_command`` the motor moves ``motor_delay_ns`` after the cue.
    ``final`` marks the end of the calibration (finished or cancelled): relax from then on.
    """

    calibration_id: Annotated[str, Field(min_length=1, max_length=64)]
    seq: NonNegativeInt  # per calibration, one per cue
    protocol: str
    step: NonNegativeInt  # 0-based index of the step; == steps for the final cue
    steps: NonNegativeInt
    condition: Annotated[int, Field(ge=1, le=3)]  # orthosis.protocols.Condition
    text: str
    instruction: Intent
    label: Intent
    duration_ns: NonNegativeInt
    motor_command: MotorCommand | None = None
    motor_delay_ns: NonNegativeInt | None = None
    sensor_time_ns: NonNegativeInt
    wall_time_ns: NonNegativeInt
    final: bool = False


class CalibrationMotorCommand(Message):
    """The protocol's motor command while a calibration runs, repeated faster than the motor
    bridge's watchdog timeout (its heartbeat); ``active=False`` ends calibration control."""

    calibration_id: Annotated[str, Field(min_length=1, max_length=64)]
    seq: NonNegativeInt
    active: bool
    command: MotorCommand
    wall_time_ns: NonNegativeInt


M = TypeVar("M", bound=Message)


def encode(message: Message) -> bytes:
    return message.model_dump_json().encode()


def decode(schema: type[M], payload: bytes | bytearray | memoryview | str) -> M:
    """Validate a JSON payload against ``schema``; raise ``InvalidInputError`` naming the fault."""
    try:
        data = payload if isinstance(payload, str) else bytes(payload)
        return schema.model_validate_json(data)
    except ValidationError as error:
        first = error.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "<message>"
        value = first.get("input")
        shown = repr(value) if not isinstance(value, (dict, list)) else type(value).__name__
        raise InvalidInputError(
            f"{schema.__name__}: field {where!r}: {first['msg']} (got {shown[:80]})"
            + (f"; {error.error_count() - 1} more" if error.error_count() > 1 else "")
        ) from None
