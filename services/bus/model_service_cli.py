"""What the services that run a model per device (inference, oracle) share: their common
settings, their common command-line flags, and a ``main`` that loads the models and runs."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal, Protocol, TypeVar

import zenoh
from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from orthosis.errors import ModelFormatError
from orthosis.model.model_file import Model
from orthosis_services.bus.device_settings import DeviceIds
from orthosis_services.bus.model_source import (
    check_model_paths,
    load_device_models,
    parse_device_models,
)
from orthosis_services.bus.service_runtime import (
    add_service_arguments,
    parse_service_settings,
    run_service,
)

logger = logging.getLogger(__name__)


class ModelServiceSettings(BaseSettings):
    """Fields of every model-running service; subclasses set ``env_prefix`` and add theirs."""

    model_config = SettingsConfigDict(
        # "ignore": a shared settings file holds other services' settings too; misspelt names
        # under a service's own prefix are refused by bus.settings_from_args.
        extra="ignore",
        frozen=True,
    )

    devices: DeviceIds
    model: Path | None = Field(None, description="model file of every device without its own")
    device_models: Annotated[dict[str, Path], NoDecode] = Field(
        default_factory=dict, description="per-device model files, e.g. d1=a.json,d2=b.json"
    )
    model_query_attempts: int = Field(
        5, ge=0, le=100, description="start-up queries of keys.model for a newer model (0: none)"
    )
    query_config: bool = Field(True, description="ask keys.config for the current config")
    event_interval_s: float = Field(
        1.0, gt=0.0, description="at most one rejection event per device, topic and reason"
    )
    resync_after_s: float = Field(
        1.0, gt=0.0, description="silence after which a stream may restart its numbering"
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"

    @field_validator("device_models", mode="before")
    @classmethod
    def _parse_device_models(cls, value: Any) -> Any:
        return parse_device_models(value)

    @model_validator(mode="after")
    def _every_device_has_a_model(self) -> ModelServiceSettings:
        check_model_paths(self.devices, self.model, self.device_models)
        return self


S = TypeVar("S", bound=ModelServiceSettings)


class Serving(Protocol):
    def serve(self, stop: Any) -> None: ...


def model_service_parser(prog: str, description: str, env_prefix: str) -> argparse.ArgumentParser:
    """The flags every model-running service takes; the caller adds its own before parsing."""
    # SUPPRESS: only arguments actually given override the environment and the settings file.
    parser = argparse.ArgumentParser(
        prog=prog, description=description, argument_default=argparse.SUPPRESS
    )
    parser.add_argument(
        "--device", dest="devices", action="append", metavar="ID",
        help=f"device to serve, repeatable (env {env_prefix}DEVICES=d1,d2)",
    )  # fmt: skip
    parser.add_argument(
        "--model", metavar="PATH", help="model file (orthosis train -o) of every device"
    )
    parser.add_argument(
        "--device-model", dest="device_models", action="append", metavar="ID=PATH",
        help="model file of one device, repeatable (overrides --model for that device)",
    )  # fmt: skip
    parser.add_argument(
        "--model-query-attempts", type=int, metavar="N",
        help="start-up queries of keys.model for a newer model than the file's (5; 0: none)",
    )  # fmt: skip
    parser.add_argument(
        "--query-config", action=argparse.BooleanOptionalAction,
        help="ask keys.config for the current config at start-up (on)",
    )  # fmt: skip
    parser.add_argument(
        "--event-interval-s", type=float, metavar="S",
        help="minimum interval between rejection events of one kind (1)",
    )  # fmt: skip
    parser.add_argument(
        "--resync-after-s", type=float, metavar="S",
        help="silence after which a stream may restart its sequence numbers (1)",
    )  # fmt: skip
    return parser


def run_model_service(
    parser: argparse.ArgumentParser,
    argv: list[str] | None,
    settings_class: type[S],
    service: str,
    make: Callable[[zenoh.Session, S, dict[str, Model]], Serving],
) -> int:
    """Parse, validate (exit 2 on bad settings), load every device's model (exit 1 if one
    does not load), then run the service until SIGINT/SIGTERM."""
    add_service_arguments(parser)
    settings, bus = parse_service_settings(parser, argv, settings_class)
    try:
        models = load_device_models(settings.devices, settings.model, settings.device_models)
    except ModelFormatError as error:
        logger.error("%s: %s", service, error)
        return 1
    return run_service(
        service, bus, lambda session, stop: make(session, settings, models).serve(stop)
    )
