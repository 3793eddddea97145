"""Which message schema travels on which topic of a device, and the JSON schema of each one as
MCAP stores it (``jsonschema`` encoding, so Foxglove can open and plot the files)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from orthosis.wire.messages import (
    SCHEMA_VERSION,
    Acknowledgement,
    CalibrationMotorCommand,
    Cue,
    DeviceConfig,
    EmgSample,
    Event,
    FeatureVector,
    IntentMessage,
    JointAngleSample,
    LabelSample,
    LearnerOutputs,
    Message,
    ModelAnnouncement,
    MotorCommandMessage,
    MotorPositionSample,
    MotorState,
    OracleStatus,
    Override,
    PressureSample,
)

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

# The topic below ``orthosis/<device>/`` -> its schema (docs/pipeline-contract.md's table).
TOPIC_SCHEMAS: Mapping[str, type[Message]] = MappingProxyType(
    {
        "sensors/emg": EmgSample,
        "sensors/imu": JointAngleSample,
        "sensors/pressure": PressureSample,
        "sensors/motor": MotorPositionSample,
        "label": LabelSample,
        "features": FeatureVector,
        "learners": LearnerOutputs,
        "intent": IntentMessage,
        "oracle/status": OracleStatus,
        "model": ModelAnnouncement,
        "config": DeviceConfig,
        "motor/command": MotorCommandMessage,
        "motor/state": MotorState,
        "override": Override,
        "override/therapist": Override,
        "events": Event,
        "ack": Acknowledgement,
        "calibration/cue": Cue,
        "calibration/motor": CalibrationMotorCommand,
        "simulation/true_intent": LabelSample,
        "simulation/button": Override,
    }
)


def schema_of_topic(topic: str) -> type[Message] | None:
    """The schema of ``topic`` (e.g. ``"sensors/emg"``), or None for a topic we do not know."""
    return TOPIC_SCHEMAS.get(topic)


def schema_name(schema: type[Message]) -> str:
    """The MCAP schema name, versioned so that a reader can tell schema generations apart."""
    return f"orthosis.{schema.__name__}.v{SCHEMA_VERSION}"


def json_schema(schema: type[Message]) -> dict[str, Any]:
    """The JSON schema of the messages ``decode(schema, ...)`` accepts, with its dialect named
    (pydantic generates draft 2020-12)."""
    document: dict[str, Any] = {"$schema": JSON_SCHEMA_DIALECT}
    document.update(schema.model_json_schema(mode="validation"))
    return document


def json_schema_bytes(schema: type[Message]) -> bytes:
    return json.dumps(json_schema(schema), separators=(",", ":")).encode()
