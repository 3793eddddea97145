"""The command line generated from the services' settings classes: a flag for every field,
the published flag names unchanged, help with the defaults, repeatable lists, and the
command line over the environment over the settings file, misspelt names refused."""

from __future__ import annotations

import argparse
import importlib
import os
from pathlib import Path
from types import ModuleType
from typing import Literal

import pytest
from pydantic import Field
from pydantic_settings import SettingsConfigDict

from orthosis_services import bus
from orthosis_services.bus.service_settings import ServiceSettings, cli_flag, environment_only
from orthosis_services.control_plane.settings import ControlPlaneSettings
from orthosis_services.device_emulator.settings import EmulatorSettings
from orthosis_services.gateway.settings import GatewaySettings
from orthosis_services.inference.settings import InferenceSettings
from orthosis_services.motor_bridge.settings import MotorBridgeSettings
from orthosis_services.oracle.settings import OracleServiceSettings
from orthosis_services.recorder.settings import RecorderSettings
from orthosis_services.standardiser.settings import StandardiserSettings

SETTINGS: dict[str, type[ServiceSettings]] = {
    "gateway": GatewaySettings,
    "standardiser": StandardiserSettings,
    "inference": InferenceSettings,
    "oracle": OracleServiceSettings,
    "motor_bridge": MotorBridgeSettings,
    "recorder": RecorderSettings,
    "control_plane": ControlPlaneSettings,
    "device_emulator": EmulatorSettings,
}
SHARED_FLAGS = {
    "--log-level", "--mode", "--connect", "--listen", "--multicast-scouting",
    "--no-multicast-scouting", "--zenoh-config", "--settings-file",
}  # fmt: skip
STREAM_FLAGS = {"--device", "--event-interval-s", "--resync-after-s"}
MODEL_FLAGS = STREAM_FLAGS | {
    "--model", "--device-model", "--model-query-attempts", "--query-config", "--no-query-config",
}  # fmt: skip
# What the launcher, the docs and the operators' scripts use: a rename breaks them.
PUBLISHED_FLAGS: dict[str, set[str]] = {
    "gateway": {
        "--device", "--event-interval-s", "--source", "--seed", "--script", "--follow-cues",
        "--no-follow-cues", "--emg-kind", "--duration-s", "--recording", "--port", "--baud",
        "--pacing", "--speed", "--lockstep-timeout-s", "--lockstep-window", "--linger",
        "--no-linger", "--wait-for",
        "--reconnect", "--no-reconnect",
        "--myo-address",
    },
    "standardiser": STREAM_FLAGS | {
        "--model", "--emg-kind", "--envelope-window-samples", "--max-time-jump-s",
        "--alignment-lateness-ms", "--query-model", "--no-query-model",
    },
    "inference": MODEL_FLAGS | {"--oracle-wait-ms", "--lockstep", "--no-lockstep"},
    "oracle": MODEL_FLAGS,
    "motor_bridge": STREAM_FLAGS | {
        "--model-version", "--watchdog-timeout-ms", "--calibration-lapse-s", "--state-rate-hz",
        "--query-model", "--no-query-model", "--motor", "--port", "--baud",
    },
    "device_emulator": {
        "--device", "--event-interval-s", "--port-dir", "--seed", "--emg-kind",
        "--heartbeat-timeout-ms",
    },
    "recorder": {
        "--device", "--event-interval-s", "--key-expression", "--output", "--directory",
        "--chunk-size-bytes", "--flush-interval-s", "--rotate-size-bytes",
        "--rotate-duration-s", "--compression", "--queue-capacity",
    },
    "control_plane": {
        "--host", "--port", "--tls-certificate", "--tls-key", "--database", "--tokens-file",
        "--development", "--no-development", "--device", "--cors-origin", "--ack-timeout-s",
        "--snapshot-every-updates",
    },
}  # fmt: skip
# Secrets and installation limits: set only by the environment or the settings file.
ENVIRONMENT_ONLY = {
    ("control_plane", "tokens"), ("control_plane", "rate_window_s"),
    ("control_plane", "max_body_bytes"),
    ("recorder", "max_payload_bytes"), ("motor_bridge", "min_position_counts"),
    ("motor_bridge", "max_position_counts"), ("motor_bridge", "max_speed_counts_per_s"),
}  # fmt: skip


class ToySettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="ORTHOSIS_TOY_")

    interval_s: float = Field(1.5, gt=0.0, description="how often")
    retries: int = Field(3, description="attempts (0: none)")
    enabled: bool = Field(True, description="whether it runs")
    colour: Literal["red", "green"] = Field("red", description="the colour")
    names: list[str] = Field(
        default_factory=list, description="a name", json_schema_extra=cli_flag("--name")
    )
    output: Path | None = Field(None, description="a file", json_schema_extra=cli_flag(metavar="F"))
    secret: str = Field("", description="a secret", json_schema_extra=environment_only())
    percent: float = Field(50.0, description="share in %")


@pytest.fixture(autouse=True)
def no_orthosis_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """The shell's own ORTHOSIS_* variables must not leak into these tests."""
    for name in list(os.environ):
        if name.startswith("ORTHOSIS_"):
            monkeypatch.delenv(name)


def cli_module(service: str) -> ModuleType:
    return importlib.import_module(f"orthosis_services.{service}.cli")


def parser_of(service: str) -> argparse.ArgumentParser:
    parser: argparse.ArgumentParser = cli_module(service).build_parser()
    return parser


def flags_of(parser: argparse.ArgumentParser) -> set[str]:
    return {flag for action in parser._actions for flag in action.option_strings} - {
        "-h",
        "--help",
    }


def action_of(parser: argparse.ArgumentParser, dest: str) -> argparse.Action:
    (action,) = [action for action in parser._actions if action.dest == dest]
    return action


def toy_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="toy")
    bus.add_settings_arguments(parser, ToySettings)
    return parser


@pytest.mark.parametrize("service", list(SETTINGS))
def test_every_setting_has_its_flag_and_every_flag_its_setting(service: str) -> None:
    parser = parser_of(service)
    dests = {action.dest for action in parser._actions} - {"help"}
    fields = set(SETTINGS[service].model_fields)
    hidden = {name for owner, name in ENVIRONMENT_ONLY if owner == service}
    assert fields - dests == hidden
    own_dests = {d for d in dests if not d.startswith("zenoh_")} - {"settings_file"}
    assert own_dests == fields - hidden


@pytest.mark.parametrize("service", list(SETTINGS))
def test_the_published_flag_names_stay(service: str) -> None:
    assert flags_of(parser_of(service)) == PUBLISHED_FLAGS[service] | SHARED_FLAGS


@pytest.mark.parametrize("service", list(SETTINGS))
def test_every_service_prints_its_help(service: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        cli_module(service).main(["--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: orthosis-{service.replace('_', '-')} ")
    assert "--settings-file FILE" in text
    assert f"ORTHOSIS_{service.upper()}_<NAME>" in " ".join(text.split())


def test_help_shows_the_description_and_the_default() -> None:
    parser = toy_parser()
    assert action_of(parser, "interval_s").help == "how often (default 1.5)"
    assert action_of(parser, "retries").help == "attempts (0: none; default 3)"
    assert action_of(parser, "enabled").help == "whether it runs (default on)"
    assert action_of(parser, "colour").help == "the colour (default red)"
    assert action_of(parser, "output").help == "a file"  # None: the description says
    assert action_of(parser, "names").help == "a name (repeatable; env ORTHOSIS_TOY_NAMES)"
    assert "share in %%" in str(action_of(parser, "percent").help)
    text = " ".join(parser.format_help().split())
    assert "share in % (default 50)" in text
    assert "--log-level {DEBUG,INFO,WARNING,ERROR} log level (default INFO)" in text


def test_the_real_services_help_shows_their_defaults() -> None:
    text = " ".join(parser_of("motor_bridge").format_help().split())
    assert "--watchdog-timeout-ms MS hold the motor when no fresh intent" in text
    assert "wall or sensor time (default 100)" in text
    assert "--query-model, --no-query-model" in text
    recorder = " ".join(parser_of("recorder").format_help().split())
    assert "chunk compression (default zstd)" in recorder
    assert "[--output FILE | --directory DIR]" in recorder


def test_the_flag_kind_follows_the_field_type() -> None:
    parser = toy_parser()
    assert action_of(parser, "interval_s").type is float
    assert action_of(parser, "interval_s").metavar == "S"
    assert action_of(parser, "retries").metavar == "N"
    assert isinstance(action_of(parser, "enabled"), argparse.BooleanOptionalAction)
    assert action_of(parser, "colour").choices == ["red", "green"]
    assert action_of(parser, "output").type is Path
    assert action_of(parser, "output").metavar == "F"
    assert "secret" not in {action.dest for action in parser._actions}
    args = parser.parse_args(["--no-enabled", "--colour", "green", "--output", "x.mcap"])
    assert vars(args) == {"enabled": False, "colour": "green", "output": Path("x.mcap")}
    with pytest.raises(SystemExit) as exit_:
        parser.parse_args(["--colour", "blue"])
    assert exit_.value.code == 2


def test_a_list_setting_takes_repeated_flags() -> None:
    parser = parser_of("inference")
    args = parser.parse_args(
        ["--device", "d1", "--device", "d2", "--device-model", "d1=a.json",
         "--device-model", "d2=b.json"]
    )  # fmt: skip
    settings = bus.settings_from_args(InferenceSettings, args)
    assert settings.devices == ["d1", "d2"]
    assert settings.device_models == {"d1": Path("a.json"), "d2": Path("b.json")}


def test_the_environment_fills_what_the_command_line_omits(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    settings_file = tmp_path / "orthosis.env"
    settings_file.write_text(
        "ORTHOSIS_MOTOR_BRIDGE_STATE_RATE_HZ=50\nORTHOSIS_MOTOR_BRIDGE_WATCHDOG_TIMEOUT_MS=300\n"
        "ORTHOSIS_MOTOR_BRIDGE_MAX_SPEED_COUNTS_PER_S=1000\n"
    )
    monkeypatch.setenv("ORTHOSIS_MOTOR_BRIDGE_DEVICES", "d1, d2")
    monkeypatch.setenv("ORTHOSIS_MOTOR_BRIDGE_WATCHDOG_TIMEOUT_MS", "250")
    monkeypatch.setenv("ORTHOSIS_MOTOR_BRIDGE_CALIBRATION_LAPSE_S", "3")
    args = parser_of("motor_bridge").parse_args(
        ["--calibration-lapse-s", "4", "--settings-file", str(settings_file)]
    )
    settings = bus.settings_from_args(MotorBridgeSettings, args)
    assert settings.calibration_lapse_s == 4.0  # command line over environment
    assert settings.devices == ["d1", "d2"]  # environment
    assert settings.watchdog_timeout_ms == 250.0  # environment over settings file
    assert settings.state_rate_hz == 50.0  # settings file
    assert settings.max_speed_counts_per_s == 1000.0  # environment only: from the file
    assert settings.resync_after_s == 1.0  # default


def test_a_misspelt_environment_setting_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ORTHOSIS_MOTOR_BRIDGE_WATCHDOG_TIMEOUT", "250")
    args = parser_of("motor_bridge").parse_args(["--device", "d1"])
    with pytest.raises(bus.UnknownSettingError, match="ORTHOSIS_MOTOR_BRIDGE_WATCHDOG_TIMEOUT;"):
        bus.settings_from_args(MotorBridgeSettings, args)


@pytest.mark.parametrize(
    ("argv", "environment", "reason"),
    [
        (["--device", "d1"], {"ORTHOSIS_RECORDER_OUTPT": "x.mcap"}, "ORTHOSIS_RECORDER_OUTPT"),
        (["--device", "d1", "--chunk-size-bytes", "1"], {}, "chunk_size_bytes"),
        (["--device", "d1"], {}, "exactly one of output"),
        ([], {"ORTHOSIS_RECORDER_OUTPUT": "x.mcap"}, "devices\n  Field required"),
    ],
)
def test_bad_settings_exit_2_naming_the_fault(
    argv: list[str],
    environment: dict[str, str],
    reason: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    for name, value in environment.items():
        monkeypatch.setenv(name, value)
    with pytest.raises(SystemExit) as exit_:
        cli_module("recorder").main(argv)
    assert exit_.value.code == 2
    assert reason in capsys.readouterr().err


def test_exclusive_settings_are_refused_together(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        parser_of("recorder").parse_args(["--output", "a.mcap", "--directory", "b"])
    assert exit_.value.code == 2
    assert "not allowed with argument --output" in capsys.readouterr().err


def test_environment_only_settings_are_named_in_the_help_not_as_flags() -> None:
    parser = parser_of("control_plane")
    assert "--tokens" not in flags_of(parser)
    epilog = " ".join(str(parser.epilog).split())
    assert "ORTHOSIS_CONTROL_PLANE_TOKENS ('role:name:token' entries" in epilog
    assert "ORTHOSIS_CONTROL_PLANE_RATE_WINDOW_S" in epilog


def test_bus_flags_are_absent_unless_given_whatever_the_parser_default() -> None:
    # The replay command's parser has real defaults; the bus flags must still be absent
    # when not given, so that the environment can fill them in.
    parser = argparse.ArgumentParser(argument_default=None)
    bus.add_bus_arguments(parser)
    assert vars(parser.parse_args([])) == {}
    args = parser.parse_args(["--connect", "tcp/10.0.0.1:1", "--connect", "tcp/10.0.0.2:1"])
    assert bus.bus_settings_from_args(args).connect == ["tcp/10.0.0.1:1", "tcp/10.0.0.2:1"]


def test_a_field_no_flag_can_carry_is_refused() -> None:
    class Undescribed(ServiceSettings):
        quiet: bool = False

    class Unflaggable(ServiceSettings):
        pairs: dict[str, int] | list[int] = Field(default_factory=dict, description="x")

    with pytest.raises(TypeError, match="'quiet' of Undescribed has no description"):
        bus.add_settings_arguments(argparse.ArgumentParser(), Undescribed)
    with pytest.raises(TypeError, match="'pairs': no command-line flag"):
        bus.add_settings_arguments(argparse.ArgumentParser(), Unflaggable)
