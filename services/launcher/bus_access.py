"""Who may use the bus of ``orthosis up``: credentials for every service and for monitors,
generated at each start, and the embedded router's access control.

Zenoh enforces all of it (user/password authentication, access control); nothing here checks a
message itself. Files, all written by this module only (the directory mode 0700, files 0600)::

    zenoh/users            every user the router accepts (``user:password`` per line)
    zenoh/pipeline-users   the users a service accepts on its own peer links: no monitor
    zenoh/<service>.json5  a service's own credentials (it is started with --zenoh-config)
    zenoh-monitor.json5    a ready client config with read-only credentials, for researchers

What each may do (enforced by the router; the services' peer links accept pipeline users
only, so a monitor can reach the pipeline through the router alone):

* the pipeline (every service and the control plane): everything under ``orthosis/**``,
  batches included;
* monitors: subscribe (batches too), query, see presence; no put, delete, queryable or
  liveliness token;
* anyone else: cannot connect at all, so cannot read either.

Fresh passwords at every start rotate the credentials: a config copied from an earlier run
no longer connects (a session already open stays connected until it closes).
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from orthosis.wire import keys

MONITOR_USER = "monitor"
MONITOR_CONFIG_NAME = "zenoh-monitor.json5"

_EVERY_MESSAGE = [
    "put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
    "liveliness_token", "declare_liveliness_subscriber", "liveliness_query",
]  # fmt: skip
_MONITOR_REQUESTS = [
    "declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query",
]  # fmt: skip
# ``**`` never matches the verbatim ``@batch`` chunk: the batches are named on their own.
# A monitor may read them too (the same messages; a benchmark watching many devices does).
_PIPELINE_KEYS = [f"{keys.ROOT}/**", f"{keys.ROOT}/{keys.BATCH_CHUNK}/**"]
_MONITOR_KEYS = _PIPELINE_KEYS


@dataclass(frozen=True)
class BusAccess:
    """The credentials of one ``orthosis up`` run."""

    router_users: Path
    service_configs: Mapping[str, Path]
    monitor_config: Path
    pipeline_users: tuple[str, ...]

    def secure_router(self, config: zenoh.Config) -> zenoh.Config:
        """Require a password of every link to the router, and apply the access control
        (unless the router's config file enables an access control of its own)."""
        config.insert_json5(
            "transport/auth/usrpwd", json.dumps({"dictionary_file": str(self.router_users)})
        )
        if not json.loads(config.get_json("access_control/enabled")):
            config.insert_json5("access_control", json.dumps(router_access_control(self)))
        return config


def router_access_control(access: BusAccess) -> dict[str, Any]:
    """The router's ``access_control`` section: deny unless a rule below allows."""
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {
                "id": "pipeline",
                "messages": _EVERY_MESSAGE,
                "flows": ["ingress", "egress"],
                "permission": "allow",
                "key_exprs": _PIPELINE_KEYS,
            },
            {
                # What a monitor may ask for: data, replies to queries, presence.
                "id": "monitor-requests",
                "messages": _MONITOR_REQUESTS,
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": _MONITOR_KEYS,
            },
            {
                # What it gets back. Nothing it sends is a put, delete, reply or token.
                "id": "monitor-deliveries",
                "messages": ["put", "delete", "reply", "liveliness_token"],
                "flows": ["egress"],
                "permission": "allow",
                "key_exprs": _MONITOR_KEYS,
            },
        ],
        "subjects": [
            {"id": "pipeline", "usernames": list(access.pipeline_users)},
            {"id": "monitors", "usernames": [MONITOR_USER]},
        ],
        "policies": [
            {"rules": ["pipeline"], "subjects": ["pipeline"]},
            {"rules": ["monitor-requests", "monitor-deliveries"], "subjects": ["monitors"]},
        ],
    }


def prepare_bus_access(state_root: Path, services: Iterable[str], endpoint: str) -> BusAccess:
    """New credentials for ``services`` and a monitor of the router at ``endpoint``, written
    under ``state_root`` (raises ``OSError``). Every earlier password stops working."""
    directory = state_root / "zenoh"
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(directory, 0o700)  # mkdir's mode is not applied to a directory that existed
    pipeline = {name: secrets.token_urlsafe(24) for name in services}
    monitor_password = secrets.token_urlsafe(24)
    router_users = directory / "users"
    pipeline_users = directory / "pipeline-users"
    _write_private(pipeline_users, _dictionary(pipeline))
    _write_private(router_users, _dictionary({**pipeline, MONITOR_USER: monitor_password}))
    configs = {}
    for name, password in pipeline.items():
        configs[name] = directory / f"{name}.json5"
        usrpwd = {"user": name, "password": password, "dictionary_file": str(pipeline_users)}
        _write_private(configs[name], _config_text({"transport": {"auth": {"usrpwd": usrpwd}}}))
    monitor_config = state_root / MONITOR_CONFIG_NAME
    _write_private(monitor_config, monitor_config_text(endpoint, monitor_password))
    return BusAccess(router_users, configs, monitor_config, tuple(pipeline))


def monitor_config_text(endpoint: str, password: str) -> str:
    """A Zenoh client config that reads the bus at ``endpoint`` as the monitor user."""
    config = {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": MONITOR_USER, "password": password}}},
    }
    header = (
        "// Read-only access to the bus of `orthosis up` (written at its start; the next\n"
        "// start changes the password). zenoh.Config.from_file(this file), or\n"
        "// ORTHOSIS_ZENOH_CONFIG_FILE for an orthosis tool that only reads.\n"
    )
    return header + _config_text(config)


def _dictionary(users: Mapping[str, str]) -> str:
    return "".join(f"{user}:{password}\n" for user, password in users.items())


def _config_text(config: Mapping[str, Any]) -> str:
    return json.dumps(config, indent=2) + "\n"  # JSON is JSON5


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path``, readable by this user only, whatever mode it had."""
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "w") as file:
        os.fchmod(file.fileno(), 0o600)  # O_CREAT's mode does not apply to an existing file
        file.write(text)
