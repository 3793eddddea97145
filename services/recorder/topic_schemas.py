"""The topic → schema map now lives in the core (``orthosis.topic_schemas``, pure) so that
readers, importers and replay share it; re-exported here for the recorder's callers."""

from orthosis.topic_schemas import (
    JSON_SCHEMA_DIALECT,
    TOPIC_SCHEMAS,
    json_schema,
    json_schema_bytes,
    schema_name,
    schema_of_topic,
)

__all__ = [
    "JSON_SCHEMA_DIALECT",
    "TOPIC_SCHEMAS",
    "json_schema",
    "json_schema_bytes",
    "schema_name",
    "schema_of_topic",
]
