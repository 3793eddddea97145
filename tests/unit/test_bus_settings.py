"""Bus settings: command line over environment over settings file, refused typos and bad
endpoints, and the zenoh.Config they make (no session is opened)."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import pytest

from orthosis_services import bus


def parse_bus_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(argument_default=argparse.SUPPRESS)
    bus.add_service_arguments(parser)
    return parser.parse_args(argv)


def test_defaults_connect_a_client_to_the_local_router(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("ORTHOSIS_ZENOH_"):
            monkeypatch.delenv(name)
    settings = bus.bus_settings_from_args(parse_bus_args([]))
    config = bus.make_zenoh_config(settings)
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/endpoints")) == [bus.DEFAULT_ENDPOINT]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def test_a_router_connects_nowhere_by_default() -> None:
    settings = bus.BusSettings(mode="router", listen=["tcp/127.0.0.1:7447"])
    assert settings.connect_endpoints == []
    config = bus.make_zenoh_config(settings)
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_command_line_beats_environment_beats_settings_file(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    settings_file = tmp_path / "orthosis.env"
    settings_file.write_text("ORTHOSIS_ZENOH_MODE=peer\nORTHOSIS_ZENOH_LISTEN=tcp/0.0.0.0:1\n")
    monkeypatch.setenv("ORTHOSIS_ZENOH_CONNECT", "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447")
    monkeypatch.setenv("ORTHOSIS_ZENOH_MODE", "client")
    args = parse_bus_args(["--mode", "router", "--settings-file", str(settings_file)])
    settings = bus.bus_settings_from_args(args)
    assert settings.mode == "router"  # command line
    assert settings.connect == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]  # environment
    assert settings.listen == ["tcp/0.0.0.0:1"]  # settings file


def test_one_settings_file_serves_several_services_but_typos_are_refused(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    settings_file = tmp_path / "orthosis.env"
    settings_file.write_text("ORTHOSIS_ZENOH_MODE=peer\nORTHOSIS_MOTOR_BRIDGE_DEVICES=d1\n")
    args = parse_bus_args(["--settings-file", str(settings_file)])
    assert bus.bus_settings_from_args(args).mode == "peer"
    monkeypatch.setenv("ORTHOSIS_ZENOH_CONECT", "tcp/127.0.0.1:1")
    with pytest.raises(bus.UnknownSettingError, match="ORTHOSIS_ZENOH_CONECT"):
        bus.bus_settings_from_args(args)
    with pytest.raises(bus.UnknownSettingError, match="does not exist"):
        bus.load_settings(bus.BusSettings, {}, tmp_path / "missing.env")


def test_invalid_bus_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="proto/address"):
        bus.BusSettings(connect=["127.0.0.1:7447"])
    with pytest.raises(ValueError, match="needs at least one connect endpoint"):
        bus.BusSettings(mode="client", connect=[])


def test_of_two_gossiping_peers_only_one_dials_unless_a_config_file_says_otherwise(
    tmp_path: Path,
) -> None:
    # Both dialling at once left pairs of peers with no link (zenoh_config explains).
    key = "scouting/gossip/autoconnect_strategy"
    config = bus.make_zenoh_config(bus.BusSettings(mode="peer"))
    assert json.loads(config.get_json(key)) == {
        "peer": {"to_router": "always", "to_peer": "greater-zid"}
    }
    own = tmp_path / "zenoh.json5"
    own.write_text('{scouting: {gossip: {autoconnect_strategy: {peer: {to_peer: "always"}}}}}')
    config = bus.make_zenoh_config(bus.BusSettings(mode="peer", config_file=own))
    assert json.loads(config.get_json(key))["peer"]["to_peer"] == "always"
