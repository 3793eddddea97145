"""Settings of the oracle service: command line, ``ORTHOSIS_ORACLE_*`` environment
variables, a ``--settings-file`` (dotenv), then these defaults."""

from __future__ import annotations

from pydantic_settings import SettingsConfigDict

from orthosis_services.bus.model_service_cli import ModelServiceSettings


class OracleServiceSettings(ModelServiceSettings):
    model_config = SettingsConfigDict(env_prefix="ORTHOSIS_ORACLE_")
