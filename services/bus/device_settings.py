"""The ``devices`` setting every service has: one or more device ids, from repeated
``--device`` flags or a comma-separated environment value, each checked, none twice; and the
``key_expressions`` filter of the services that read whatever a monitor could (recorder,
Foxglove bridge): each under ``orthosis/``."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import AfterValidator, BeforeValidator, Field
from pydantic_settings import NoDecode

from orthosis.wire.keys import ROOT, check_device_id


def split_comma_list(value: Any) -> Any:
    """``"d1, d2"`` (an environment variable) → ``["d1", "d2"]``; lists pass unchanged."""
    if isinstance(value, str):
        return [part.strip() for part in value.split(",") if part.strip()]
    return value


def check_devices(value: list[str]) -> list[str]:
    for device in value:
        check_device_id(device)
    duplicates = sorted({device for device in value if value.count(device) > 1})
    if duplicates:
        raise ValueError(f"devices given more than once: {duplicates}")
    return value


# NoDecode: pydantic-settings must not parse the environment value as JSON; we split it.
DeviceIds = Annotated[
    list[str],
    NoDecode,
    BeforeValidator(split_comma_list),
    Field(min_length=1),
    AfterValidator(check_devices),
]


def check_under_root(value: list[str]) -> list[str]:
    for expression in value:
        if not expression.startswith(f"{ROOT}/"):
            raise ValueError(f"key expression {expression!r} is not under {ROOT}/")
    return value


KeyExpressions = Annotated[
    list[str], NoDecode, BeforeValidator(split_comma_list), AfterValidator(check_under_root)
]
