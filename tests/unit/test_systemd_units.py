"""The systemd units of deploy/systemd, read as systemd reads them (a repeated key adds to the
list, an empty one resets it), checked against the project: a unit for every service, each
running its console script in orthosis.target, ordered as ``orthosis up`` starts and stops
them, restarted and hardened alike, and started from orthosis.env.example without a setting
the service would refuse. No systemd is involved: the files are parsed, not run."""

from __future__ import annotations

import configparser
import importlib
import inspect
import os
import re
import shlex
import tomllib
from collections.abc import Mapping
from functools import cache
from pathlib import Path
from typing import Any

import pytest
from pydantic_settings import BaseSettings

from orthosis_services.bus.service_settings import ServiceSettings, settings_from_args
from orthosis_services.bus.zenoh_config import BUS_ENV_PREFIX, BusSettings, bus_settings_from_args
from orthosis_services.launcher.service_plan import SERVICES, PlanInputs, plan

REPO = Path(__file__).resolve().parents[2]
SYSTEMD = REPO / "deploy" / "systemd"
ENV_EXAMPLE = SYSTEMD / "orthosis.env.example"
TARGET = "orthosis.target"
BIN = "/opt/orthosis/.venv/bin/"
ENV_FILE = "/etc/orthosis/orthosis.env"
STATE = Path("/var/lib")
# Console scripts that are no service of a clinic host: the launcher of a one-machine run,
# the emulated orthosis (a real one is hardware), and the Foxglove bridge, which runs on the
# researcher's side of a tunnel (docs/operations.md, "Across machines").
NOT_UNITS = frozenset({"orthosis", "orthosis-device-emulator", "orthosis-foxglove-bridge"})
CLASSIFIER = ("standardiser", "inference", "oracle")
# The recorder's hardening, which every unit repeats (the device access aside).
HARDENING = {
    "NoNewPrivileges": "yes",
    "ProtectSystem": "strict",
    "ProtectHome": "yes",
    "PrivateTmp": "yes",
    "ProtectKernelTunables": "yes",
    "ProtectKernelModules": "yes",
    "ProtectControlGroups": "yes",
    "RestrictAddressFamilies": "AF_INET AF_INET6 AF_UNIX AF_NETLINK",
    "LockPersonality": "yes",
}
SERIAL_CLASSES = ("char-ttyACM", "char-ttyUSB")
_ASSIGNMENT = re.compile(r"^(?P<name>[A-Za-z_][A-Za-z0-9_]*)=(?P<value>.*)$")
_COMMENTED_ASSIGNMENT = re.compile(r"^#\s*(?P<name>ORTHOSIS_[A-Z0-9_]+)=")


class _Repeated(dict[str, Any]):
    """configparser's ``dict_type``: while reading, each value is a list of lines; a key seen
    again extends it instead of replacing it, so every occurrence is kept, as systemd does."""

    def __setitem__(self, key: str, value: Any) -> None:
        if isinstance(value, list) and isinstance(self.get(key), list):
            self[key].extend(value)
        else:
            super().__setitem__(key, value)


class _UnitParser(configparser.RawConfigParser):
    def optionxform(self, optionstr: str) -> str:
        return optionstr  # systemd's keys are case-sensitive


class Unit:
    def __init__(self, path: Path) -> None:
        self.name = path.name
        parser = _UnitParser(strict=False, interpolation=None, dict_type=_Repeated)
        parser.read_string(path.read_text(), source=str(path))
        self._sections: dict[str, dict[str, list[str]]] = {}
        for section in parser.sections():
            self._sections[section] = {
                key: _systemd_list(raw) for key, raw in parser.items(section, raw=True)
            }

    def values(self, section: str, key: str) -> list[str]:
        """Every occurrence of ``key`` (after the last empty one, which resets the list)."""
        return self._sections.get(section, {}).get(key, [])

    def value(self, section: str, key: str) -> str:
        values = self.values(section, key)
        assert len(values) == 1, f"{self.name}: [{section}] {key} given {len(values)} times"
        return values[0]

    def words(self, section: str, key: str) -> list[str]:
        """A list setting (``After=a b``, repeated or not) as its items."""
        return [word for value in self.values(section, key) for word in value.split()]

    def exec_start(self) -> list[str]:
        return shlex.split(self.value("Service", "ExecStart"))


def _systemd_list(raw: str) -> list[str]:
    occurrences = raw.split("\n")
    if "" in occurrences:
        occurrences = occurrences[len(occurrences) - occurrences[::-1].index("") :]
    return occurrences


@cache
def scripts() -> dict[str, str]:
    """``[project.scripts]``: console script name → entry point."""
    with (REPO / "pyproject.toml").open("rb") as file:
        project: dict[str, Any] = tomllib.load(file)["project"]
    return dict(project["scripts"])


@cache
def units() -> dict[str, Unit]:
    """``orthosis-<service>`` → its unit."""
    return {path.stem: Unit(path) for path in sorted(SYSTEMD.glob("orthosis-*.service"))}


def unit_name(service: str) -> str:
    """``motor_bridge`` (the package and liveliness name) → ``orthosis-motor-bridge``."""
    return "orthosis-" + service.replace("_", "-")


def package_of(script: str) -> str:
    """The service package of a console script, from its entry point
    (``orthosis_services.<package>.cli:main``)."""
    match = re.fullmatch(r"orthosis_services\.(?P<package>\w+)\.cli:main", scripts()[script])
    assert match is not None, f"{script}: entry point {scripts()[script]!r} is no service's"
    return match["package"]


def settings_class(package: str) -> type[ServiceSettings]:
    """The settings class of ``orthosis_services.<package>``: the one in its settings module
    with the service's own prefix, ``ORTHOSIS_<PACKAGE>_``."""
    module = importlib.import_module(f"orthosis_services.{package}.settings")
    prefix = f"ORTHOSIS_{package.upper()}_"
    found = [
        cls
        for _, cls in inspect.getmembers(module, inspect.isclass)
        if issubclass(cls, ServiceSettings) and cls.model_config.get("env_prefix") == prefix
    ]
    assert len(found) == 1, f"{package}: settings classes with prefix {prefix}: {found}"
    return found[0]


def env_names(cls: type[BaseSettings]) -> set[str]:
    prefix = str(cls.model_config.get("env_prefix", "")).upper()
    return {prefix + name.upper() for name in cls.model_fields}


def env_example() -> dict[str, str]:
    """The example as systemd's ``EnvironmentFile=`` reads it: ``NAME=value`` lines, comments
    on lines of their own."""
    assignments: dict[str, str] = {}
    for number, line in enumerate(ENV_EXAMPLE.read_text().splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        match = _ASSIGNMENT.match(line)
        assert match is not None, f"orthosis.env.example:{number}: not NAME=value: {line!r}"
        assert match["name"] not in assignments, f"line {number}: {match['name']} again"
        # systemd keeps a "#" after a value as part of the value: a comment there is a typo.
        assert " #" not in match["value"], f"line {number}: a comment after a value"
        assignments[match["name"]] = match["value"]
    return assignments


def starts_after() -> dict[str, set[str]]:
    """unit → the units it starts after (and so stops before), directly, from After= in the
    unit and Before= in the others."""
    graph: dict[str, set[str]] = {name: set() for name in units()}
    for name, unit in units().items():
        for other in unit.words("Unit", "After"):
            if other.startswith("orthosis-"):
                graph[name].add(other.removesuffix(".service"))
        for other in unit.words("Unit", "Before"):
            if other.startswith("orthosis-"):
                graph.setdefault(other.removesuffix(".service"), set()).add(name)
    return graph


def transitively_after(graph: Mapping[str, set[str]], name: str) -> set[str]:
    seen: set[str] = set()
    todo = list(graph.get(name, ()))
    while todo:
        other = todo.pop()
        if other not in seen:
            seen.add(other)
            todo.extend(graph.get(other, ()))
    return seen


def launcher_plan() -> dict[str, tuple[int, int]]:
    """``orthosis up``'s (start wave, stop phase) of every service that has a unit."""
    inputs = PlanInputs(
        devices=("d1",),
        seed=0,
        connect="tcp/127.0.0.1:7447",
        model_path=Path("model.json"),
        model_version=1,
        recordings_dir=Path("recordings"),
        log_dir=Path("logs"),
        control_plane_database=Path("control-plane.sqlite3"),
        control_plane_tokens=Path("tokens"),
        ports_dir=Path("ports"),
    )
    wanted = [name for name in SERVICES if unit_name(name) not in NOT_UNITS]
    return {
        unit_name(planned.name): (planned.start_wave, planned.spec.stop_phase)
        for planned in plan(wanted, inputs)
    }


@pytest.fixture
def example_environment(monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    """The process environment of a unit: the example's settings and no other ORTHOSIS_*."""
    for name in list(os.environ):
        if name.startswith("ORTHOSIS_"):
            monkeypatch.delenv(name)
    environment = env_example()
    for name, value in environment.items():
        monkeypatch.setenv(name, value)
    return environment


# --- which units ---------------------------------------------------------------------------


def test_every_service_has_a_unit_and_every_unit_a_service() -> None:
    assert set(scripts()) >= NOT_UNITS, "an exclusion names no console script any more"
    assert set(units()) == set(scripts()) - NOT_UNITS


def test_every_launcher_service_but_the_emulator_has_a_unit() -> None:
    assert {unit_name(name) for name in SERVICES} - set(units()) == {"orthosis-device-emulator"}


@pytest.mark.parametrize("name", sorted(set(scripts()) - NOT_UNITS))
def test_exec_start_runs_the_services_console_script(name: str) -> None:
    unit = units()[name]
    argv = unit.exec_start()
    assert argv[0] == BIN + name
    assert name in scripts()
    package_of(name)  # a service's cli module
    assert unit.value("Service", "User") == "orthosis"
    assert unit.value("Service", "Group") == "orthosis"
    assert unit.value("Service", "EnvironmentFile") == ENV_FILE


# --- the target ----------------------------------------------------------------------------


def test_the_target_starts_at_boot_and_names_no_service_itself() -> None:
    target = Unit(SYSTEMD / TARGET)
    assert target.words("Install", "WantedBy") == ["multi-user.target"]
    # Each host enables its own services; a Wants= here would start all of them everywhere.
    for key in ("Wants", "Requires", "BindsTo"):
        assert not [w for w in target.words("Unit", key) if w.startswith("orthosis-")], key


@pytest.mark.parametrize("name", sorted(set(scripts()) - NOT_UNITS))
def test_each_unit_is_part_of_and_wanted_by_the_target(name: str) -> None:
    unit = units()[name]
    assert TARGET in unit.words("Unit", "PartOf")
    assert unit.words("Install", "WantedBy") == [TARGET]


# --- the order -----------------------------------------------------------------------------


def test_ordering_names_existing_units_without_a_cycle() -> None:
    graph = starts_after()
    assert set(graph) == set(units()), "After=/Before= names a unit that does not exist"
    for name in graph:
        assert name not in transitively_after(graph, name), f"{name} is ordered after itself"


def test_systemd_order_keeps_every_order_of_orthosis_up() -> None:
    """Wherever the launcher starts one service in a later wave, or stops it in an earlier
    phase, than another, the unit starts after the other's (systemd stops in reverse)."""
    graph = starts_after()
    launcher = launcher_plan()
    assert set(launcher) == set(units())
    for name, (wave, phase) in launcher.items():
        for other, (other_wave, other_phase) in launcher.items():
            if wave > other_wave or phase < other_phase:
                assert other in transitively_after(graph, name), f"{name} not after {other}"


def test_the_gateway_starts_after_every_other_service() -> None:
    after = transitively_after(starts_after(), "orthosis-gateway")
    assert after == set(units()) - {"orthosis-gateway"}


def test_the_motor_bridge_stops_after_the_classifier_and_before_the_recorder() -> None:
    graph = starts_after()
    for service in CLASSIFIER:
        assert "orthosis-motor-bridge" in transitively_after(graph, unit_name(service))
    assert "orthosis-motor-bridge" in transitively_after(graph, "orthosis-gateway")
    assert transitively_after(graph, "orthosis-motor-bridge") == {"orthosis-recorder"}


def test_the_recorder_starts_first_and_stops_last() -> None:
    graph = starts_after()
    assert transitively_after(graph, "orthosis-recorder") == set()
    for name in set(units()) - {"orthosis-recorder"}:
        assert "orthosis-recorder" in transitively_after(graph, name)


def test_the_motor_bridge_waits_before_letting_go() -> None:
    # The watchdog must have held the motor before the bridge's SIGTERM.
    stop = shlex.split(units()["orthosis-motor-bridge"].value("Service", "ExecStop"))
    assert stop[0] == "/usr/bin/sleep"
    watchdog_ms = float(env_example()["ORTHOSIS_MOTOR_BRIDGE_WATCHDOG_TIMEOUT_MS"])
    assert float(stop[1]) * 1e3 > watchdog_ms


# --- restart, stop, hardening --------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(set(scripts()) - NOT_UNITS))
def test_restart_and_stop_policy(name: str) -> None:
    unit = units()[name]
    assert unit.value("Service", "Restart") == "on-failure"
    assert float(unit.value("Service", "RestartSec")) > 0
    assert "2" in unit.words("Service", "RestartPreventExitStatus")  # a configuration error
    assert int(unit.value("Unit", "StartLimitIntervalSec")) > 0
    assert int(unit.value("Unit", "StartLimitBurst")) > 0
    assert unit.value("Service", "KillSignal") == "SIGTERM"
    assert unit.value("Service", "KillMode") == "mixed"
    assert 0 < float(unit.value("Service", "TimeoutStopSec")) <= 60
    assert "network-online.target" in unit.words("Unit", "After")
    assert "network-online.target" in unit.words("Unit", "Wants")


def seconds(value: str) -> float:
    """A systemd time span as these units write it: ``2s``, ``500ms`` or bare seconds."""
    match = re.fullmatch(r"(?P<number>\d+(?:\.\d+)?)(?P<unit>ms|s)?", value)
    assert match is not None, f"not a time span these units use: {value!r}"
    return float(match["number"]) / (1e3 if match["unit"] == "ms" else 1.0)


@pytest.mark.parametrize("name", sorted(set(scripts()) - NOT_UNITS))
def test_readiness_and_watchdog_come_from_the_service_itself(name: str) -> None:
    unit = units()[name]
    assert unit.value("Service", "Type") == "notify"
    assert unit.value("Service", "NotifyAccess") == "main"  # not a child the service started
    assert 0 < seconds(unit.value("Service", "TimeoutStartSec")) <= 300
    # Half of it is the ping interval; the service loops beat at least every second.
    assert 2 <= seconds(unit.value("Service", "WatchdogSec")) <= 30
    # A watchdog kill (SIGABRT) leaves every thread's traceback in the journal.
    assert "PYTHONFAULTHANDLER=1" in unit.words("Service", "Environment")
    assert unit.values("Service", "WatchdogSignal") == []


def test_the_motor_bridge_is_watched_most_closely() -> None:
    watchdog = {name: seconds(u.value("Service", "WatchdogSec")) for name, u in units().items()}
    assert watchdog["orthosis-motor-bridge"] == min(watchdog.values())
    assert watchdog["orthosis-motor-bridge"] <= 2


@pytest.mark.parametrize("name", sorted(set(scripts()) - NOT_UNITS))
def test_no_unit_is_bound_to_another_service(name: str) -> None:
    """Only the target stops a unit with another: bound to the classifier, the motor bridge
    would stop with it, and it must outlive it to hold the motor."""
    unit = units()[name]
    for key in ("BindsTo", "Requires", "Requisite", "PartOf"):
        bound = [word for word in unit.words("Unit", key) if word.startswith("orthosis-")]
        assert not bound, f"{key}={bound}"


@pytest.mark.parametrize("name", sorted(set(scripts()) - NOT_UNITS))
def test_the_service_says_when_it_serves(name: str) -> None:
    """Type=notify waits for READY=1: the service's code must send it (LIVENESS.serving(),
    directly or through serve_devices), or systemd fails its start after TimeoutStartSec."""
    package = REPO / "services" / package_of(name)
    source = "\n".join(path.read_text() for path in package.glob("*.py"))
    assert "LIVENESS.serving()" in source or "serve_devices(" in source
    runner = (REPO / "services" / "bus" / "device_runner.py").read_text()
    assert "LIVENESS.serving()" in runner


def test_the_recorder_has_time_to_finish_its_file() -> None:
    assert float(units()["orthosis-recorder"].value("Service", "TimeoutStopSec")) >= 30


def opens_serial_ports(name: str) -> bool:
    return "ports" in settings_class(package_of(name)).model_fields


def test_the_serial_services_are_the_gateway_and_the_motor_bridge() -> None:
    serial = {name for name in units() if opens_serial_ports(name)}
    assert serial == {"orthosis-gateway", "orthosis-motor-bridge"}


@pytest.mark.parametrize("name", sorted(set(scripts()) - NOT_UNITS))
def test_hardening(name: str) -> None:
    unit = units()[name]
    for key, value in HARDENING.items():
        assert unit.value("Service", key) == value, key
    if opens_serial_ports(name):
        assert unit.values("Service", "PrivateDevices") in ([], ["no"])
        assert unit.value("Service", "DevicePolicy") in ("closed", "strict")
        allowed = [value.split() for value in unit.values("Service", "DeviceAllow")]
        for device_class in SERIAL_CLASSES:
            assert [device_class, "rw"] in allowed, device_class
        assert "dialout" in unit.words("Service", "SupplementaryGroups")
    else:
        assert unit.value("Service", "PrivateDevices") == "yes"
        assert unit.values("Service", "DeviceAllow") == []


# --- the environment file ------------------------------------------------------------------


def test_every_orthosis_name_in_the_example_is_a_setting_of_its_service() -> None:
    known = {BUS_ENV_PREFIX: env_names(BusSettings)}
    for name in units():
        cls = settings_class(package_of(name))
        known[str(cls.model_config["env_prefix"])] = env_names(cls)
    names = list(env_example())
    names += [
        match["name"]
        for line in ENV_EXAMPLE.read_text().splitlines()
        if (match := _COMMENTED_ASSIGNMENT.match(line))
    ]
    for variable in names:
        assert variable.startswith("ORTHOSIS_"), variable
        prefixes = [prefix for prefix in known if variable.startswith(prefix)]
        assert prefixes, f"{variable}: the prefix of no service on a unit"
        assert variable in known[max(prefixes, key=len)], f"{variable}: no such setting"


def test_the_example_sets_the_watchdog_of_a_networked_deployment() -> None:
    assert env_example()["ORTHOSIS_MOTOR_BRIDGE_WATCHDOG_TIMEOUT_MS"] == "80"


@pytest.mark.usefixtures("example_environment")
@pytest.mark.parametrize("name", sorted(set(scripts()) - NOT_UNITS))
def test_each_service_accepts_its_command_line_and_the_example(name: str) -> None:
    """The service's own start: its parser over ExecStart's arguments, then its settings and
    bus settings from them and the environment, unknown names refused; no session opened."""
    package = package_of(name)
    cli = importlib.import_module(f"orthosis_services.{package}.cli")
    args = cli.build_parser().parse_args(units()[name].exec_start()[1:])
    settings = settings_from_args(settings_class(package), args)
    bus = bus_settings_from_args(args)
    assert bus.mode == "client"
    assert bus.config_file is not None
    devices: list[str] = getattr(settings, "devices", [])
    assert devices, f"{name} serves no device"


def test_the_gateway_waits_for_the_pipeline_on_every_host(
    example_environment: dict[str, str],
) -> None:
    waits = set(example_environment["ORTHOSIS_GATEWAY_WAIT_FOR"].split(","))
    pipeline = {name for name in SERVICES if unit_name(name) in units()}
    assert waits == pipeline - {"gateway", "control_plane"}


def test_the_classifier_reads_the_installed_model(example_environment: dict[str, str]) -> None:
    for service in CLASSIFIER:
        model = Path(example_environment[f"ORTHOSIS_{service.upper()}_MODEL"])
        assert model.is_relative_to(STATE / "orthosis" / "models"), service


def test_the_recorder_writes_into_its_state_directory(
    example_environment: dict[str, str],
) -> None:
    state = STATE / units()["orthosis-recorder"].value("Service", "StateDirectory")
    assert Path(example_environment["ORTHOSIS_RECORDER_DIRECTORY"]) == state


def test_the_control_plane_serves_https_on_the_clinic_address_with_its_own_credentials(
    example_environment: dict[str, str],
) -> None:
    unit = units()["orthosis-control-plane"]
    state = STATE / unit.value("Service", "StateDirectory")
    cli = importlib.import_module("orthosis_services.control_plane.cli")
    args = cli.build_parser().parse_args(unit.exec_start()[1:])
    settings: Any = settings_from_args(settings_class("control_plane"), args)
    assert settings.scheme == "https"
    assert settings.host not in ("127.0.0.1", "::1", "localhost", "0.0.0.0", "::")
    assert not settings.development
    assert settings.database.is_relative_to(state)
    assert settings.tokens_file is not None
    assert settings.tokens_file.is_relative_to(state)
    # Not the pipeline's certificate: the router grants the control plane less.
    bus = bus_settings_from_args(args)
    assert str(bus.config_file) != example_environment["ORTHOSIS_ZENOH_CONFIG_FILE"]
