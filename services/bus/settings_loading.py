"""Loading a service's ``BaseSettings``: given values (from the command line) over environment
over a dotenv ``--settings-file`` over defaults, refusing misspelt setting names.

Settings classes use ``extra="ignore"`` so that one dotenv file can hold the settings of
several services; misspelt names under a class's own prefix are caught here instead.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from dotenv import dotenv_values
from pydantic_settings import BaseSettings

from orthosis_services.bus.errors import ServiceError

S = TypeVar("S", bound=BaseSettings)


class UnknownSettingError(ServiceError, ValueError):
    """An environment variable or settings-file entry under a settings prefix names no setting."""


def load_settings(cls: type[S], given: Mapping[str, Any], env_file: Path | None) -> S:
    """``cls(**given)`` completed from the environment, then ``env_file``, then defaults."""
    prefix = str(cls.model_config.get("env_prefix", "")).upper()
    known = {prefix + name.upper() for name in cls.model_fields}
    names = set(os.environ)
    if env_file is not None:
        if not env_file.is_file():
            raise UnknownSettingError(f"settings file {str(env_file)!r} does not exist")
        names |= set(dotenv_values(env_file))
    unknown = sorted(n for n in names if n.upper().startswith(prefix) and n.upper() not in known)
    if prefix and unknown:
        raise UnknownSettingError(
            f"unknown setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}"
        )
    return cls(_env_file=env_file, **given)
