"""What the services that run a model per device (inference, oracle) share: their common
settings and a ``main`` that loads every device's model and runs the service."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import zenoh
from pydantic import Field, field_validator, model_validator
from pydantic_settings import NoDecode

from orthosis.errors import ModelFormatError
from orthosis.model.model_file import Model
from orthosis_services.bus.model_source import (
    check_model_paths,
    load_device_models,
    parse_device_models,
)
from orthosis_services.bus.service_runtime import Serving, parse_service_settings, run_service
from orthosis_services.bus.service_settings import StreamServiceSettings, cli_flag

logger = logging.getLogger(__name__)


class ModelServiceSettings(StreamServiceSettings):
    """Fields of every model-running service; subclasses set ``env_prefix`` and add theirs."""

    model: Path | None = Field(
        None,
        description="model file (orthosis train -o) of every device without its own",
        json_schema_extra=cli_flag(metavar="PATH"),
    )
    device_models: Annotated[dict[str, Path], NoDecode] = Field(
        default_factory=dict,
        description="model file of one device, overriding --model for that device",
        json_schema_extra=cli_flag("--device-model", metavar="ID=PATH"),
    )
    model_query_attempts: int = Field(
        5,
        ge=0,
        le=100,
        description="start-up queries of keys.model for a newer model than the file's (0: none)",
    )
    query_config: bool = Field(
        True, description="ask keys.config for the current config at start-up"
    )

    @field_validator("device_models", mode="before")
    @classmethod
    def _parse_device_models(cls, value: Any) -> Any:
        return parse_device_models(value)

    @model_validator(mode="after")
    def _every_device_has_a_model(self) -> ModelServiceSettings:
        check_model_paths(self.devices, self.model, self.device_models)
        return self


S = TypeVar("S", bound=ModelServiceSettings)


def run_model_service(
    parser: argparse.ArgumentParser,
    argv: list[str] | None,
    settings_class: type[S],
    service: str,
    make: Callable[[zenoh.Session, S, dict[str, Model]], Serving],
) -> int:
    """Parse, validate (exit 2 on bad settings), load every device's model (exit 1 if one
    does not load), then run the service until SIGINT/SIGTERM."""
    settings, bus = parse_service_settings(parser, argv, settings_class)
    try:
        models = load_device_models(settings.devices, settings.model, settings.device_models)
    except ModelFormatError as error:
        logger.error("%s: %s", service, error)
        return 1
    return run_service(
        service, bus, lambda session, stop: make(session, settings, models).serve(stop)
    )
