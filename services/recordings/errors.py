"""The root exception of the recording tools, and the hint every damaged-file error carries."""

from __future__ import annotations

from orthosis.errors import InvalidInputError
from orthosis_services.bus import ServiceError

REPAIR_HINT = "salvage its complete messages with: orthosis recording repair {path}"


class RecordingsError(ServiceError, InvalidInputError):
    """A recording cannot be read, written, repaired or imported; the message says why.
    Also an ``InvalidInputError``: whoever handles bad input files handles these."""


class DamagedRecordingError(RecordingsError):
    """An MCAP file is truncated (never finished) or corrupt; ``repair`` can salvage it."""


class ForeignRecordingError(RecordingsError):
    """A valid MCAP file that is not an orthosis recording (or of an unknown layout)."""


class NewerSchemaError(RecordingsError):
    """The recording's schema version is newer than this software understands."""
