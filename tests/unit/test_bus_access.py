"""The credentials ``orthosis up`` writes: private files, a fresh password per start, configs
Zenoh accepts as they are."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import zenoh

from orthosis_services.launcher.bus_access import MONITOR_USER, prepare_bus_access

SERVICES = ("gateway", "inference", "control_plane")
ENDPOINT = "tcp/127.0.0.1:7447"


def users(path: Path) -> dict[str, str]:
    return dict(line.split(":", 1) for line in path.read_text().split())


def test_every_file_is_private_even_one_that_existed_readable(tmp_path: Path) -> None:
    (tmp_path / "zenoh").mkdir(mode=0o755)
    (tmp_path / "zenoh" / "users").write_text("old:secret\n")
    (tmp_path / "zenoh" / "users").chmod(0o644)
    access = prepare_bus_access(tmp_path, SERVICES, ENDPOINT)
    assert stat.S_IMODE((tmp_path / "zenoh").stat().st_mode) == 0o700
    written = [access.router_users, access.monitor_config, *access.service_configs.values()]
    for path in written:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    assert "old" not in users(access.router_users)


def test_each_service_has_its_own_password_and_monitors_reach_only_the_router(
    tmp_path: Path,
) -> None:
    access = prepare_bus_access(tmp_path, SERVICES, ENDPOINT)
    router = users(access.router_users)
    assert set(router) == {*SERVICES, MONITOR_USER}
    assert len(set(router.values())) == len(router)
    for name, path in access.service_configs.items():
        usrpwd = json.loads(path.read_text())["transport"]["auth"]["usrpwd"]
        assert (usrpwd["user"], usrpwd["password"]) == (name, router[name])
        assert MONITOR_USER not in users(Path(usrpwd["dictionary_file"]))
    assert access.pipeline_users == SERVICES


def test_a_new_start_changes_every_password(tmp_path: Path) -> None:
    first = users(prepare_bus_access(tmp_path, SERVICES, ENDPOINT).router_users)
    second = users(prepare_bus_access(tmp_path, SERVICES, ENDPOINT).router_users)
    assert all(first[user] != second[user] for user in first)


def test_zenoh_accepts_the_configs(tmp_path: Path) -> None:
    access = prepare_bus_access(tmp_path, SERVICES, ENDPOINT)
    monitor = zenoh.Config.from_file(str(access.monitor_config))
    assert json.loads(monitor.get_json("connect/endpoints")) == [ENDPOINT]
    assert json.loads(monitor.get_json("transport/auth/usrpwd/user")) == MONITOR_USER
    for path in access.service_configs.values():
        zenoh.Config.from_file(str(path))
    router = access.secure_router(zenoh.Config())  # Zenoh checks every rule and subject
    assert json.loads(router.get_json("access_control/default_permission")) == "deny"
    assert json.loads(router.get_json("transport/auth/usrpwd/dictionary_file")) == str(
        access.router_users
    )


def test_an_access_control_of_the_routers_own_config_file_is_kept(tmp_path: Path) -> None:
    access = prepare_bus_access(tmp_path, SERVICES, ENDPOINT)
    own = zenoh.Config()
    own.insert_json5("access_control", '{enabled: true, default_permission: "allow"}')
    router = access.secure_router(own)
    assert json.loads(router.get_json("access_control/default_permission")) == "allow"
