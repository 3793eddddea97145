"""``orthosis up``: the whole system on one machine with one command.

Opens an embedded Zenoh router in this process, trains (or loads) the model, starts every
service as its own OS process connected to that router as a peer, with credentials of its own
(``bus_access``: nobody without them can connect, monitors only read), waits until each one's
liveliness tokens are present, prints where to look, supervises the children (a child that
dies is restarted after a back-off; the motor bridge holds the motor meanwhile) and on
Ctrl-C / SIGTERM stops them in order, closes the router and exits 0.

Exit codes: 0 after a requested stop; 1 when start-up fails (the router cannot listen, the
model cannot be made, a service does not come up); 2 for bad options.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import logging
import os
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import zenoh

from orthosis.errors import OrthosisError
from orthosis.wire.messages import Event
from orthosis_services.bus import (
    DEFAULT_ENDPOINT,
    BusSettings,
    EventPublisher,
    PresenceTimeoutError,
    ServiceError,
    configure_logging,
    make_zenoh_config,
    stop_on_signals,
    wait_for_presence,
)
from orthosis_services.launcher.bus_access import BusAccess, prepare_bus_access
from orthosis_services.launcher.control_plane_access import ControlPlaneAccess, prepare_access
from orthosis_services.launcher.default_model import (
    ProvidedModel,
    given_model,
    train_default_model,
)
from orthosis_services.launcher.options import LaunchOptions
from orthosis_services.launcher.preflight import PreflightError, check_before_start
from orthosis_services.launcher.process_group import (
    ChildExit,
    ProcessGroup,
    RestartPolicy,
    SupervisionEvent,
)
from orthosis_services.launcher.recording_watch import RecordingWatch
from orthosis_services.launcher.service_plan import (
    MODEL_USERS,
    SERVICES,
    PlanInputs,
    PlannedService,
    connect_endpoint,
    plan,
)
from orthosis_services.launcher.state_dir import StateLayout, default_state_dir, run_id
from orthosis_services.launcher.where_to_look import where_to_look

logger = logging.getLogger(__name__)

SERVICE = "launcher"
_SUPERVISE_INTERVAL_S = 0.2
_PRESENCE_SLICE_S = 0.5  # short, so a child dying at start-up is noticed at once
_LOG_TAIL_LINES = 20
_RECORDING_ANNOUNCEMENT_S = 2.0


class LaunchError(ServiceError):
    """Start-up failed; the message says what and where to look."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``orthosis up`` (see ``docs/operations.md``)."""
    parser.add_argument(
        "--device", dest="devices", action="append", metavar="ID",
        help="device id to run, repeatable (default sim1)",
    )  # fmt: skip
    parser.add_argument(
        "--seed", type=int, default=0,
        help="seed of the simulated subject and of the default model's ensemble (0)",
    )  # fmt: skip
    parser.add_argument(
        "--source",
        choices=["emulator", "simulated"],
        default="emulator",
        help="emulator: the emulated orthosis on a serial line, closed loop (default); "
        "simulated: the gateway's scripted subject, whose motor follows the script",
    )
    parser.add_argument(
        "--model", type=Path, metavar="FILE",
        help="model file to run (default: train dssm-partial on a simulated calibration)",
    )  # fmt: skip
    parser.add_argument(
        "--listen", action="append", metavar="ENDPOINT",
        help=f"endpoint of the embedded router, repeatable; the services connect to the first "
        f"(default {DEFAULT_ENDPOINT})",
    )  # fmt: skip
    parser.add_argument(
        "--state-dir", type=Path, metavar="DIR",
        help=f"models, recordings and logs (default {default_state_dir()})",
    )  # fmt: skip
    parser.add_argument(
        "--services", metavar="LIST",
        help=f"comma-separated subset to start (default all: {','.join(SERVICES)})",
    )  # fmt: skip
    parser.add_argument("--no-recorder", action="store_true", help="do not record to MCAP")
    parser.add_argument(
        "--multicast-scouting", action=argparse.BooleanOptionalAction, default=False,
        help="let the router answer multicast scouting (off: endpoints are explicit)",
    )  # fmt: skip
    parser.add_argument(
        "--zenoh-config", type=Path, metavar="FILE",
        help="Zenoh JSON5 config of the embedded router (TLS, ACL...); options above win",
    )  # fmt: skip
    parser.add_argument(
        "--ready-timeout-s", type=float, default=60.0, metavar="S",
        help="how long each start-up wave may take to become ready (60)",
    )  # fmt: skip
    parser.add_argument(
        "--stop-timeout-s", type=float, default=10.0, metavar="S",
        help="how long a stopping service may take before it is killed (10)",
    )  # fmt: skip
    parser.add_argument(
        "--restart", action=argparse.BooleanOptionalAction, default=True,
        help="restart a service that dies, with back-off (on)",
    )  # fmt: skip
    parser.add_argument(
        "--log-level", choices=["DEBUG", "INFO", "WARNING", "ERROR"], default="INFO",
        help="the launcher's log level (INFO)",
    )  # fmt: skip
    parser.add_argument(
        "--control-plane-port", type=int, default=8000, metavar="PORT",
        help="HTTP port of the control plane on 127.0.0.1 (8000)",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    """Run until SIGINT/SIGTERM; the exit code."""
    try:
        options = LaunchOptions.from_args(args)
    except ValueError as error:
        print(f"orthosis up: {error}", file=sys.stderr)
        return 2
    configure_logging(options.log_level)
    stop = threading.Event()
    with stop_on_signals(stop):
        try:
            launch(options, stop)
        except LaunchError as error:
            logger.error("%s", error)
            return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="orthosis up",
        description="Run the whole system on this machine, embedded router included.",
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


def launch(options: LaunchOptions, stop: threading.Event) -> None:
    """Everything between the options and the exit code; raises ``LaunchError``."""
    started = datetime.datetime.now(datetime.UTC)
    try:
        check_before_start(options)
    except PreflightError as error:
        raise LaunchError(str(error)) from None
    try:
        layout = StateLayout.create(options.state_dir, run_id(started, os.getpid()))
    except OSError as error:
        raise LaunchError(f"cannot create the state directory: {error}") from None
    with _log_to(layout.run_logs / "launcher.log"):
        model = _provide_model(options, layout)
        if stop.is_set():
            return
        access = None
        if "control_plane" in options.services:
            try:
                access = prepare_access(layout.root, options.control_plane_port)
            except OSError as error:
                raise LaunchError(f"cannot write the control plane's token: {error}") from None
        endpoint = connect_endpoint(options.listen[0])
        try:
            bus = prepare_bus_access(layout.root, options.services, endpoint)
        except OSError as error:
            raise LaunchError(f"cannot write the bus credentials: {error}") from None
        inputs = PlanInputs(
            devices=options.devices,
            seed=options.seed,
            connect=endpoint,
            model_path=model.path if model else None,
            model_version=model.version if model else 0,
            recordings_dir=layout.recordings,
            log_dir=layout.run_logs,
            control_plane_port=options.control_plane_port,
            control_plane_database=access.database if access else None,
            control_plane_tokens=access.tokens_file if access else None,
            source=options.source,
            ports_dir=layout.ports,
            zenoh_configs=bus.service_configs,
        )
        services = plan(options.services, inputs)
        with _open_router(options, bus) as router:
            _run_services(router, services, options, layout, model, access, bus, stop)


def _provide_model(options: LaunchOptions, layout: StateLayout) -> ProvidedModel | None:
    try:
        if options.model is not None:
            return given_model(options.model)
        if MODEL_USERS.isdisjoint(options.services):
            return None  # nothing to run it: do not spend the training time
        return train_default_model(layout.models, options.seed)
    except (OrthosisError, OSError) as error:
        raise LaunchError(f"cannot use the model: {error}") from None
    except ImportError as error:
        raise LaunchError(
            f"cannot train the default model ({error}); give one with --model FILE"
        ) from None


@contextlib.contextmanager
def _open_router(options: LaunchOptions, bus: BusAccess) -> Iterator[zenoh.Session]:
    settings = BusSettings(
        mode="router",
        listen=list(options.listen),
        connect=[],
        multicast_scouting=options.multicast_scouting,
        config_file=options.zenoh_config,
    )
    try:
        router = zenoh.open(bus.secure_router(make_zenoh_config(settings)))
    except zenoh.ZError as error:
        raise LaunchError(
            f"cannot open the embedded Zenoh router on {', '.join(options.listen)}: {error} "
            "(is another router or `orthosis up` using the port? choose one with --listen)"
        ) from None
    with router:
        logger.info("embedded Zenoh router listening on %s", ", ".join(options.listen))
        yield router
    logger.info("router closed")


def _run_services(
    router: zenoh.Session,
    services: list[PlannedService],
    options: LaunchOptions,
    layout: StateLayout,
    model: ProvidedModel | None,
    access: ControlPlaneAccess | None,
    bus: BusAccess,
    stop: threading.Event,
) -> None:
    group = ProcessGroup(
        [service.spec for service in services], policy=RestartPolicy(enabled=options.restart)
    )
    recording = None
    if any(service.name == "recorder" for service in services):
        recording = RecordingWatch(router, options.devices[0])  # before the recorder starts
    try:
        for wave in sorted({service.start_wave for service in services}):
            members = [service for service in services if service.start_wave == wave]
            try:
                group.start(service.name for service in members)
            except OSError as error:  # no such interpreter, no room for a log file...
                raise LaunchError(f"cannot start the services: {error}") from None
            layout.write_pids(group.pids())
            if not _wait_ready(router, group, members, options.ready_timeout_s, stop):
                return  # stopped while starting: a requested stop, not a failure
        # The recorder announces its file right after its token: this wait is short.
        path = recording.next_path(_RECORDING_ANNOUNCEMENT_S) if recording else None
        print(where_to_look(options, services, layout, model, path, bus, access), flush=True)
        _supervise(group, options.devices, layout, recording, EventPublisher(router), stop)
    finally:
        codes = group.stop(options.stop_timeout_s)
        layout.write_pids(group.pids())
        if recording is not None:
            recording.close()
        unclean = {name: code for name, code in codes.items() if code != 0}
        if unclean:
            logger.warning("services that did not exit cleanly: %s", unclean)
        logger.info("all services stopped")


def _supervise(
    group: ProcessGroup,
    devices: tuple[str, ...],
    layout: StateLayout,
    recording: RecordingWatch | None,
    publish: EventPublisher,
    stop: threading.Event,
) -> None:
    """Until ``stop``: restart what dies (see ``process_group``), say so on the log and the
    bus, and say which file a restarted recorder writes."""
    while not stop.wait(_SUPERVISE_INTERVAL_S):
        happened = group.supervise()
        for event in happened:
            _report(event, group, devices, publish)
        if happened:
            layout.write_pids(group.pids())
        while recording is not None and (path := recording.next_path(0.0)) is not None:
            logger.info("recording to %s", path)


def _wait_ready(
    router: zenoh.Session,
    group: ProcessGroup,
    wave: list[PlannedService],
    timeout_s: float,
    stop: threading.Event,
) -> bool:
    """Wait for every service of ``wave``; False if ``stop`` was set meanwhile. Raises
    ``LaunchError`` naming the service that exited or did not come up in time."""
    deadline = time.monotonic() + timeout_s
    for service in wave:
        while True:
            try:
                wait_for_presence(router, service.ready_keys, timeout_s=_PRESENCE_SLICE_S)
                logger.info("%s is ready", service.name)
                break
            except PresenceTimeoutError as error:
                missing = error.missing
            for member in wave:
                code = group.exit_code(member.name)
                if code is not None:
                    raise LaunchError(
                        f"{member.name} exited with code {code} during start-up; "
                        + _log_excerpt(group, member.name)
                    )
            if stop.is_set():
                return False
            if time.monotonic() > deadline:
                raise LaunchError(
                    f"{service.name} did not come up within {timeout_s:g} s "
                    f"(no liveliness token {', '.join(missing)}); "
                    + _log_excerpt(group, service.name)
                )
    return True


def _report(
    event: SupervisionEvent,
    group: ProcessGroup,
    devices: tuple[str, ...],
    publish: EventPublisher,
) -> None:
    """Log a child's death or restart and tell the bus, so a remote monitor sees it too."""
    if isinstance(event, ChildExit):
        if event.restart_in_s is None:
            then = "it stays down (--no-restart)"
        else:
            then = f"restarting it in {event.restart_in_s:g} s"
        text = (
            f"{event.name} (pid {event.pid}) exited with code {event.exit_code} after "
            f"{event.ran_s:.1f} s; {then}"
        )
        logger.warning("%s; %s", text, _log_excerpt(group, event.name))
        kind, severity = "service_exited", "warning"
        details: dict[str, object] = {
            "service": event.name, "exit_code": event.exit_code,
            "restart_in_s": event.restart_in_s,
        }  # fmt: skip
    else:
        text = f"{event.name} restarted (pid {event.pid}, restart {event.restarts})"
        logger.info("%s", text)
        kind, severity = "service_restarted", "info"
        details = {"service": event.name, "pid": event.pid, "restarts": event.restarts}
    for device in devices:
        publish(
            Event(
                device=device, service=SERVICE, kind=kind, severity=severity, text=text,
                wall_time_ns=time.time_ns(), details=details,
            )
        )  # fmt: skip


def _log_excerpt(group: ProcessGroup, name: str) -> str:
    path = group.log_path(name)
    try:
        lines = path.read_text(errors="replace").splitlines()[-_LOG_TAIL_LINES:]
    except OSError:
        return f"its log {path} cannot be read"
    body = "\n".join(f"    {line}" for line in lines)
    return f"the end of its log {path}:\n{body}"


@contextlib.contextmanager
def _log_to(path: Path) -> Iterator[None]:
    """Also write the launcher's log records to ``path`` while the block runs."""
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        yield
    finally:
        root.removeHandler(handler)
        handler.close()
