"""The settings bases the services derive from, and the command line generated from a settings
class: each setting is declared once, as a field, and becomes a flag, an environment variable
and a settings-file entry.

A field ``event_interval_s: float = Field(1.0, description="...")`` becomes
``--event-interval-s S`` with ``type=float`` and the help ``... (default 1)``; a ``bool``
becomes ``--name/--no-name``, a ``Literal`` a choice, a ``list`` (or a ``dict`` of ``KEY=VALUE``
items) a repeatable flag. ``json_schema_extra=cli_flag(...)`` renames a flag, sets its metavar,
puts it in an argument group or a mutually exclusive group; ``environment_only()`` keeps a field
(a secret, say) off the command line.
"""

from __future__ import annotations

import argparse
import types
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

from pydantic import Field, JsonValue
from pydantic.fields import FieldInfo
from pydantic_settings import BaseSettings, SettingsConfigDict

from orthosis_services.bus.device_settings import DeviceIds
from orthosis_services.bus.settings_loading import load_settings

S = TypeVar("S", bound=BaseSettings)
LogLevel = Literal["DEBUG", "INFO", "WARNING", "ERROR"]
COMMON_GROUP = "every service"

# A field name's unit suffix is the flag's metavar, so the help says what the number means.
_UNIT_METAVARS = {"_s": "S", "_ms": "MS", "_hz": "HZ"}
_SCALAR_TYPES: tuple[type, ...] = (int, float, str, Path)


def cli_flag(
    flag: str | None = None,
    *,
    metavar: str | None = None,
    group: str | None = None,
    exclusive: str | None = None,
) -> dict[str, JsonValue]:
    """``json_schema_extra`` of a field whose flag is not plain ``--field-name``: another
    ``flag`` name (``devices`` → ``--device``), a ``metavar``, an argument ``group`` (a help
    section), or the name of a mutually ``exclusive`` group (within ``group`` if given)."""
    extra: dict[str, JsonValue] = {
        "flag": flag, "metavar": metavar, "group": group, "exclusive": exclusive,
    }  # fmt: skip
    return {key: value for key, value in extra.items() if value is not None}


def environment_only() -> dict[str, JsonValue]:
    """``json_schema_extra`` of a field that has no flag: set only by the environment or the
    settings file (secrets, which a command line would show to every user of the machine)."""
    return {"cli": False}


class ServiceSettings(BaseSettings):
    """What every service has; a subclass sets ``env_prefix`` (``ORTHOSIS_<SERVICE>_``)."""

    model_config = SettingsConfigDict(
        # "ignore": one settings file may hold every service's settings; misspelt names under
        # a service's own prefix are refused by bus.load_settings instead.
        extra="ignore",
        frozen=True,
    )

    log_level: LogLevel = Field(
        "INFO", description="log level", json_schema_extra=cli_flag(group=COMMON_GROUP)
    )


class DeviceServiceSettings(ServiceSettings):
    """A service of a fixed set of devices that rejects (and reports) bad input."""

    devices: DeviceIds = Field(
        description="device to serve",
        json_schema_extra=cli_flag("--device", metavar="ID"),
    )
    event_interval_s: float = Field(
        1.0,
        gt=0.0,
        description="minimum interval between rejection (or drop) events of one kind, per "
        "device, topic and reason",
        json_schema_extra=cli_flag(group=COMMON_GROUP),
    )


class StreamServiceSettings(DeviceServiceSettings):
    """A device service that checks the sequence numbers of the streams it consumes."""

    resync_after_s: float = Field(
        1.0,
        gt=0.0,
        description="silence after which a stream may restart its sequence numbers",
        json_schema_extra=cli_flag(group=COMMON_GROUP),
    )


def add_settings_arguments(
    parser: argparse.ArgumentParser,
    settings_class: type[BaseSettings],
    *,
    dest_prefix: str = "",
    group: str | None = None,
) -> None:
    """One flag per field of ``settings_class`` (environment-only fields excepted), its
    destination ``dest_prefix + field name``, in ``group`` unless the field names its own.

    Every flag defaults to ``argparse.SUPPRESS`` whatever the parser's default: only the
    flags actually given reach ``settings_from_args``, the environment fills in the rest.
    Raises ``TypeError`` for a field without a description or of a type no flag can carry.
    """
    groups: dict[str, argparse._ArgumentGroup] = {}
    exclusive_groups: dict[str, argparse._MutuallyExclusiveGroup] = {}
    for name, field in settings_class.model_fields.items():
        extra = _extra(field)
        if extra.get("cli") is False:
            continue
        container: argparse._ActionsContainer = parser
        title = _text(extra, "group") or group
        if title is not None:
            if title not in groups:
                groups[title] = parser.add_argument_group(title)
            container = groups[title]
        exclusive = _text(extra, "exclusive")
        if exclusive is not None:
            if exclusive not in exclusive_groups:
                exclusive_groups[exclusive] = container.add_mutually_exclusive_group()
            container = exclusive_groups[exclusive]
        flag = _text(extra, "flag") or _plain_flag(name)
        kind = _argument_kind(name, field)
        metavar = _metavar(name, field, extra)
        if metavar is not None:
            kind["metavar"] = metavar
        container.add_argument(
            flag,
            dest=dest_prefix + name,
            default=argparse.SUPPRESS,
            help=_help(settings_class, name, field, flag),
            **kind,
        )


def settings_from_args(cls: type[S], args: argparse.Namespace, *, dest_prefix: str = "") -> S:
    """``cls`` from the parsed flags ``add_settings_arguments`` made for it, then the
    environment, then ``--settings-file``, then defaults. Raises ``ValueError`` (pydantic's
    ``ValidationError`` or ``UnknownSettingError``) naming what is wrong."""
    given: dict[str, Any] = {
        name: getattr(args, dest_prefix + name)
        for name in cls.model_fields
        if hasattr(args, dest_prefix + name)
    }
    return load_settings(cls, given, getattr(args, "settings_file", None))


def environment_epilog(
    settings_class: type[BaseSettings], group_prefixes: Mapping[str, str]
) -> str:
    """The help's last paragraph: where else the settings come from (``group_prefixes``: the
    environment prefix of each argument group of another settings class, e.g. zenoh), and
    the settings that only the environment or the settings file can give."""
    prefix = str(settings_class.model_config.get("env_prefix", ""))
    others = "".join(
        f", {group} options as {other}<NAME>" for group, other in group_prefixes.items()
    )
    text = (
        f"Options are also read from the environment, as {prefix}<NAME>{others}: NAME is "
        f"the option in capitals, - as _ ({prefix}LOG_LEVEL for --log-level) unless its help "
        "names another variable; lists are comma-separated. The command line wins over the "
        "environment, the environment over --settings-file."
    )
    hidden = [
        f"{_environment_name(settings_class, name)} ({field.description or 'no description'})"
        for name, field in settings_class.model_fields.items()
        if _extra(field).get("cli") is False
    ]
    if hidden:
        text += " Only from the environment or the file: " + "; ".join(hidden) + "."
    return text.replace("%", "%%")


def _extra(field: FieldInfo) -> dict[str, JsonValue]:
    return field.json_schema_extra if isinstance(field.json_schema_extra, dict) else {}


def _text(extra: dict[str, JsonValue], key: str) -> str | None:
    value = extra.get(key)
    return value if isinstance(value, str) else None


def _without_none(annotation: Any) -> Any:
    """``X | None`` → ``X``: an absent flag, not a flag's value, is what leaves a setting None."""
    if get_origin(annotation) in (Union, types.UnionType):
        members = [member for member in get_args(annotation) if member is not type(None)]
        if len(members) == 1:
            return members[0]
    return annotation


def _argument_kind(name: str, field: FieldInfo) -> dict[str, Any]:
    annotation = _without_none(field.annotation)
    origin = get_origin(annotation)
    if annotation is bool:
        return {"action": argparse.BooleanOptionalAction}
    if origin is Literal and all(isinstance(value, str) for value in get_args(annotation)):
        return {"choices": list(get_args(annotation))}
    if origin is list and get_args(annotation)[0] in _SCALAR_TYPES:
        return {"action": "append", "type": get_args(annotation)[0]}
    if origin is dict:
        # KEY=VALUE items, each one flag; the field's own validator parses them.
        return {"action": "append"}
    if annotation in _SCALAR_TYPES:
        return {"type": annotation}
    raise TypeError(f"setting {name!r}: no command-line flag for type {field.annotation!r}")


def _metavar(name: str, field: FieldInfo, extra: dict[str, JsonValue]) -> str | None:
    explicit = _text(extra, "metavar")
    if explicit is not None:
        return explicit
    for suffix, metavar in _UNIT_METAVARS.items():
        if name.endswith(suffix):
            return metavar
    if _without_none(field.annotation) is int:
        return "N"
    return None


def _help(settings_class: type[BaseSettings], name: str, field: FieldInfo, flag: str) -> str:
    """The description, then the default, whether the flag repeats, and the environment
    variable where its name is not the flag's (``--device``: ``..._DEVICES``)."""
    if not field.description:
        raise TypeError(f"setting {name!r} of {settings_class.__name__} has no description")
    notes = [] if field.is_required() else _default_notes(field)
    if _argument_kind(name, field).get("action") == "append":
        notes.append("repeatable")
    if flag != _plain_flag(name):
        notes.append(f"env {_environment_name(settings_class, name)}")
    text = field.description
    if notes and text.endswith(")"):  # one parenthesis, not two in a row
        text = f"{text[:-1]}; {'; '.join(notes)})"
    elif notes:
        text = f"{text} ({'; '.join(notes)})"
    return text.replace("%", "%%")  # argparse %-formats help texts


def _plain_flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _environment_name(settings_class: type[BaseSettings], name: str) -> str:
    return str(settings_class.model_config.get("env_prefix", "")).upper() + name.upper()


def _default_notes(field: FieldInfo) -> list[str]:
    """``["default X"]``, or nothing for a None or empty default: the description says what
    an absent value means."""
    value = field.get_default(call_default_factory=True)
    if value is None or (isinstance(value, list | dict) and not value):
        return []
    if isinstance(value, bool):
        return ["default on" if value else "default off"]
    if isinstance(value, float) and value.is_integer():
        return [f"default {int(value)}"]
    return [f"default {value}"]
