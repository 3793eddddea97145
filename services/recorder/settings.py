"""Settings of the recorder: command line, ``ORTHOSIS_RECORDER_*`` environment variables, a
``--settings-file`` (dotenv), then these defaults."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import SettingsConfigDict

from orthosis.wire import keys
from orthosis.wire.tick_batches import STREAM_OF_TOPIC, STREAMS
from orthosis.wire.topic_schemas import TOPIC_SCHEMAS
from orthosis_services.bus.device_settings import KeyExpressions
from orthosis_services.bus.service_settings import (
    DeviceServiceSettings,
    cli_flag,
    environment_only,
)

Compression = Literal["zstd", "lz4", "none"]


class RecorderSettings(DeviceServiceSettings):
    model_config = SettingsConfigDict(env_prefix="ORTHOSIS_RECORDER_")

    # The devices still name the presence tokens and the file when a filter is given.
    key_expressions: KeyExpressions = Field(
        default_factory=list,
        description="record only this (e.g. orthosis/d1/sensors/**); none: everything of the "
        "devices",
        json_schema_extra=cli_flag("--key-expression", metavar="KEYEXPR"),
    )
    output: Path | None = Field(
        None,
        description="the MCAP file to write (never overwritten)",
        json_schema_extra=cli_flag(metavar="FILE", exclusive="destination"),
    )
    directory: Path | None = Field(
        None,
        description="write <devices>_<UTC time>.mcap into DIR (created if missing)",
        json_schema_extra=cli_flag(metavar="DIR", exclusive="destination"),
    )
    # 64 KiB of uncompressed records is about 0.4 s of one device's traffic: a SIGKILL loses
    # at most the open chunk.
    chunk_size_bytes: int = Field(
        64 * 1024,
        ge=1024,
        le=64 * 1024 * 1024,
        description="close a compressed chunk after N bytes of records: a crash loses one chunk",
    )
    # Bounds the loss when traffic is sparse too: the open chunk is closed and handed to the
    # OS at least this often.
    flush_interval_s: float = Field(
        1.0,
        gt=0.0,
        le=60.0,
        description="close the open chunk and flush the file at least this often",
    )
    compression: Compression = Field("zstd", description="chunk compression")
    # Rotation: a new, separately finished file once the current one is this big or old.
    rotate_size_bytes: int | None = Field(
        None,
        ge=64 * 1024,
        description="start a new file (<name>.part002.mcap, ...) once the current one holds "
        "N bytes",
    )
    rotate_duration_s: float | None = Field(
        None, gt=0.0, description="start a new file once the current one is S seconds old"
    )
    queue_capacity: int = Field(
        16_384,
        ge=16,
        description="messages buffered between reception and the writer; beyond, drops",
    )
    # A guard against a runaway publisher, not a knob of a recording session.
    max_payload_bytes: int = Field(
        4 * 1024 * 1024,
        ge=1024,
        description="largest message payload recorded",
        json_schema_extra=environment_only(),
    )

    def subscriptions(self) -> list[str]:
        """What to subscribe to: the filter, or everything of each device — its streams in the
        batches the services exchange (one sample per stream and round, whatever the number
        of devices), every other known topic on its own key."""
        if self.key_expressions:
            return self.key_expressions
        others = [topic for topic in TOPIC_SCHEMAS if topic not in STREAM_OF_TOPIC]
        return [keys.batches(stream) for stream in STREAMS] + [
            f"{keys.device_root(device)}/{topic}" for device in self.devices for topic in others
        ]

    @model_validator(mode="after")
    def _one_destination(self) -> RecorderSettings:
        if (self.output is None) == (self.directory is None):
            raise ValueError("give exactly one of output (a file) and directory")
        return self
