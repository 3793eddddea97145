"""Fixtures for tests over real Zenoh: an embedded router on a free loopback port (multicast
scouting off), plain client sessions, collectors that wait on what services publish, and real
service subprocesses that are waited for by liveliness token and stopped with SIGTERM (or
killed and restarted on purpose)."""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

import pytest
import zenoh

from orthosis.errors import InvalidInputError
from orthosis.wire import keys
from orthosis.wire.messages import Message, decode, encode
from orthosis.wire.tick_batches import STREAM_OF_TOPIC, BatchItem, encode_batch
from orthosis_services.bus import (
    BusSettings,
    PresenceTimeoutError,
    make_zenoh_config,
    wait_for_presence,
)
from orthosis_services.bus.channel_pump import ChannelPump
from tests.integration.launcher_harness import Launcher, monitor_config, start_launcher

M = TypeVar("M", bound=Message)

READY_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 15.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


def put_message(session: zenoh.Session, key: str, message: Message | bytes, **options: Any) -> None:
    """Put ``message`` as the services take it: a stream topic's message (sensors, features,
    intent... ``STREAM_OF_TOPIC``) in a batch of its own, as a service publishes it; any
    other topic's on its key. ``options`` go to ``session.put`` (e.g. congestion control)."""
    payload = message if isinstance(message, bytes) else encode(message)
    device, _, topic = key.removeprefix(keys.ROOT + "/").partition("/")
    stream = STREAM_OF_TOPIC.get(topic)
    if stream is None:
        session.put(key, payload, **options)
    else:
        batch = encode_batch([BatchItem(device, topic, payload)])
        session.put(keys.batch(stream, "test"), batch, **options)


def client_config(endpoint: str) -> zenoh.Config:
    return make_zenoh_config(BusSettings(mode="client", connect=[endpoint]))


@pytest.fixture
def router_endpoint() -> Iterator[str]:
    """An embedded Zenoh router in this process; yields its ``tcp/127.0.0.1:<port>``."""
    for _attempt in range(5):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        config = make_zenoh_config(BusSettings(mode="router", listen=[endpoint], connect=[]))
        try:
            router = zenoh.open(config)
        except zenoh.ZError:  # the port was taken between probing and listening
            continue
        with router:
            yield endpoint
        return
    raise RuntimeError("could not start an embedded router on a free port")


@pytest.fixture
def session(router_endpoint: str) -> Iterator[zenoh.Session]:
    """A plain client session of the test, connected to the embedded router."""
    with zenoh.open(client_config(router_endpoint)) as client:
        yield client


class Collector(Generic[M]):
    """Receives ``schema`` messages on ``key_expr`` into a queue; ``expect`` waits for one."""

    def __init__(self, session: zenoh.Session, key_expr: str, schema: type[M]) -> None:
        self.key_expr = key_expr
        self.schema = schema
        self.seen: list[M] = []
        self._queue: queue.Queue[M] = queue.Queue()
        self._subscriber = session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(8192))
        self._thread = threading.Thread(target=self._pump, name=f"collect {key_expr}", daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        try:
            for sample in self._subscriber.handler:
                try:
                    self._queue.put(decode(self.schema, sample.payload.to_bytes()))
                except InvalidInputError as error:  # a test failure, reported by expect()
                    print(f"collector {self.key_expr}: {error}", file=sys.stderr)
        except zenoh.ZError:
            pass

    def expect(self, predicate: Callable[[M], bool], *, what: str, timeout_s: float = 10.0) -> M:
        """The first message from now on matching ``predicate``; fail after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                message = self._queue.get(timeout=remaining)
            except queue.Empty:
                break
            self.seen.append(message)
            if predicate(message):
                return message
        recent = "\n  ".join(repr(m) for m in self.seen[-8:])
        raise AssertionError(
            f"no {what} on {self.key_expr} within {timeout_s} s; last seen:\n  {recent}"
        )

    def drain(self) -> list[M]:
        """Everything received and not yet looked at, without waiting."""
        drained = []
        while True:
            try:
                drained.append(self._queue.get_nowait())
            except queue.Empty:
                self.seen.extend(drained)
                return drained

    def close(self) -> None:
        self._subscriber.undeclare()  # type: ignore[no-untyped-call]  # stub lacks "-> None"
        self._thread.join(5.0)


# The type of the ``collect`` fixture, for the tests' annotations.
Collect = Callable[[str, type[Any]], Collector[Any]]


@pytest.fixture
def collect(session: zenoh.Session) -> Iterator[Callable[[str, type[M]], Collector[M]]]:
    """Factory of collectors on the test session, closed at the end of the test."""
    collectors: list[Collector[Any]] = []

    def make(key_expr: str, schema: type[M]) -> Collector[M]:
        collector = Collector(session, key_expr, schema)
        collectors.append(collector)
        return collector

    yield make
    for collector in collectors:
        collector.close()


def wait_for_absence(session: zenoh.Session, token_keys: list[str], timeout_s: float) -> None:
    """Block until none of ``token_keys`` has a liveliness token; fail after ``timeout_s``."""
    deletions: queue.Queue[str] = queue.Queue()

    def on_change(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            deletions.put(str(sample.key_expr))

    liveliness = session.liveliness()
    pumps = [
        ChannelPump(
            liveliness.declare_subscriber(key, zenoh.handlers.FifoChannel(64)),
            on_change,
            name=f"absence {key}",
        )
        for key in token_keys
    ]
    try:
        # Declared before asking, so that a token vanishing in between is not missed.
        present = {
            str(reply.ok.key_expr)
            for key in token_keys
            for reply in liveliness.get(key, timeout=timeout_s)
            if reply.ok is not None
        }
        deadline = time.monotonic() + timeout_s
        while present:
            remaining = deadline - time.monotonic()
            try:
                present.discard(deletions.get(timeout=max(remaining, 0.0)))
            except queue.Empty:
                raise AssertionError(
                    f"liveliness tokens still present after {timeout_s:g} s: {sorted(present)}"
                ) from None
    finally:
        for pump in pumps:
            pump.close()


@dataclass
class ServiceProcess:
    """A service started as a real OS process."""

    name: str
    process: subprocess.Popen[bytes]
    log_path: Path
    exit_code: int | None = field(default=None)
    #: Killed on purpose with ``kill()``: teardown does not count its exit as a failure.
    killed: bool = field(default=False)
    #: Set by ``start_service``: start the same command again, and wait for its readiness.
    launch: Callable[[], subprocess.Popen[bytes]] | None = field(default=None, repr=False)
    wait_ready: Callable[[ServiceProcess], None] | None = field(default=None, repr=False)
    wait_gone: Callable[[], None] | None = field(default=None, repr=False)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def kill(self) -> int:
        """SIGKILL on purpose (a crash, a power cut), wait for the exit and, if started by
        ``start_service``, for its liveliness tokens to vanish. Teardown does not count this
        exit as a failure — but a process that had already exited is not marked: its own exit
        code still counts."""
        if self.exit_code is None:
            if self.process.poll() is None:
                self.process.kill()
                self.killed = True
            self.exit_code = self.process.wait(STOP_TIMEOUT_S)
        if self.killed and self.wait_gone is not None:
            self.wait_gone()
        return self.exit_code

    def restart(self) -> None:
        """Start the same command again (after ``kill()`` or ``stop()``; a running process is
        stopped first), appending to the same log, and wait until it is ready again. The
        previous run must have ended with 0 unless it was killed on purpose."""
        if self.launch is None or self.wait_ready is None or self.wait_gone is None:
            raise RuntimeError(f"{self.name} was not started by start_service: cannot restart")
        code = self.stop()
        if code != 0 and not self.killed:
            raise AssertionError(f"{self.name} exited with {code} before a restart:\n{self.log()}")
        self.wait_gone()  # else the old tokens could pass for the new process's readiness
        with self.log_path.open("ab") as log:
            log.write(f"--- {self.name} restarted ---\n".encode())
        self.process = self.launch()
        self.exit_code, self.killed = None, False
        self.wait_ready(self)

    def stop(self) -> int:
        """SIGTERM, then wait for the exit code (killing only if it hangs, which fails)."""
        if self.exit_code is None:
            if self.process.poll() is None:
                self.process.send_signal(signal.SIGTERM)
            try:
                self.exit_code = self.process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
                self.exit_code = -9
        return self.exit_code


StartService = Callable[..., ServiceProcess]


@pytest.fixture
def start_service(
    router_endpoint: str, session: zenoh.Session, tmp_path: Path
) -> Iterator[StartService]:
    """``start_service(module, service, devices, *args)`` runs
    ``python -m orthosis_services.<module> --connect <router> *args``, waits for the
    liveliness tokens ``keys.alive(device, service)``; at teardown every process still running
    is stopped with SIGTERM and must exit with code 0."""
    started: list[ServiceProcess] = []
    # The services must see the test's router only, whatever the developer's shell exports.
    environment = {k: v for k, v in os.environ.items() if not k.startswith("ORTHOSIS_")}

    def start(module: str, service: str, devices: list[str], *args: str) -> ServiceProcess:
        log_path = tmp_path / f"{module}-{len(started)}.log"
        command = [
            sys.executable,
            "-m",
            f"orthosis_services.{module}",
            "--connect",
            router_endpoint,
            *args,
        ]
        wanted = [keys.alive(device, service) for device in devices]

        def launch() -> subprocess.Popen[bytes]:
            with log_path.open("ab") as log:
                return subprocess.Popen(
                    command, stdout=log, stderr=subprocess.STDOUT, env=environment
                )

        def wait_ready(service_process: ServiceProcess) -> None:
            process = service_process.process
            deadline = time.monotonic() + READY_TIMEOUT_S
            while True:
                # Short waits, so that a process dying at start-up fails the test at once.
                try:
                    wait_for_presence(session, wanted, timeout_s=1.0)
                    return
                except PresenceTimeoutError as error:
                    if process.poll() is not None or time.monotonic() > deadline:
                        service_process.stop()
                        raise AssertionError(
                            f"{service} not ready ({error}); exit code {process.poll()}; "
                            f"log:\n{service_process.log()}"
                        ) from None

        def wait_gone() -> None:
            wait_for_absence(session, wanted, timeout_s=STOP_TIMEOUT_S)

        service_process = ServiceProcess(
            service, launch(), log_path, launch=launch, wait_ready=wait_ready, wait_gone=wait_gone
        )
        started.append(service_process)
        wait_ready(service_process)
        return service_process

    yield start
    failures = []
    for service_process in started:
        code = service_process.stop()
        if code != 0 and not service_process.killed:
            failures.append(f"{service_process.name} exited with {code}:\n{service_process.log()}")
    assert not failures, "\n".join(failures)


# The control-plane fixtures live with their harness; imported here, after everything the
# harness takes from this module, so that each test module can request them by name.
from tests.integration.control_plane_harness import model_path, start_control_plane  # noqa: E402, F401


@pytest.fixture
def launch(tmp_path: Path) -> Iterator[Callable[..., Launcher]]:
    """``launch(*args, env={...}, listen=...)`` starts ``orthosis up`` (by default on a free
    port) with a fresh state dir; at teardown it is stopped if still running."""
    started: list[Launcher] = []

    def start(*args: str, env: dict[str, str] | None = None, listen: str = "") -> Launcher:
        endpoint = listen or f"tcp/127.0.0.1:{free_port()}"
        launcher = start_launcher(tmp_path / f"run{len(started)}", endpoint, *args, env=env)
        started.append(launcher)
        return launcher

    yield start
    for launcher in started:
        launcher.stop()


@pytest.fixture
def connect() -> Iterator[Callable[[Launcher], zenoh.Session]]:
    """A monitor's session on a launcher's router, with the read-only credentials it wrote
    (opened once the launcher is up)."""
    sessions: list[zenoh.Session] = []

    def open_session(launcher: Launcher) -> zenoh.Session:
        session = zenoh.open(monitor_config(launcher))
        sessions.append(session)
        return session

    yield open_session
    for session in sessions:
        session.close()  # type: ignore[no-untyped-call]  # stub lacks "-> None"
