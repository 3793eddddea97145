"""A clinic network in network namespaces, deployed from the files in ``deploy/``:

* a *device host*: the emulated orthosis on a pseudo-terminal, the gateway, the motor bridge;
* a *compute host*: standardiser, inference, oracle, recorder;
* a *clinic router*: the real ``zenohd`` (same Zenoh version as the services), configured by
  ``deploy/zenoh-router-clinic.json5`` with this run's certificates;
* a *control host*: the control plane over HTTPS, certificate of the clinic's CA;
* a *monitor host*: a researcher with read-only credentials.

Every link is mTLS with certificates of a CA made for the run; the router's access control is
the deploy file's. Measured, and written with ``--json PATH``::

    uv run python -m tests.deployment.clinic --json clinic.json

Needs root (namespaces) and ``zenohd`` 1.10.2 on PATH, or ``--zenohd PATH``
(``cargo install zenohd --version 1.10.2 --locked``; ``.ci/run`` installs it).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from orthosis_services.launcher.default_model import train_default_model
from tests.deployment.certificates import Issued, TestAuthority
from tests.deployment.network import Clinic

DEVICE = "d1"
ZENOH_PORT = 7447
HTTPS_PORT = 8443
DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
HOSTS = ("device", "compute", "control", "monitor")
DEVICE_SERVICES = ("device_emulator", "motor_bridge")
COMPUTE_SERVICES = ("standardiser", "inference", "oracle", "recorder")
# The deploy env file's watchdog (deploy/systemd/orthosis.env.example): the motor holds
# 80 ms after the last fresh intent, so within 100 ms of a link's loss even when that last
# intent came just before it and the check runs a tick later.
DEVICE_HOST_BRIDGE = {"ORTHOSIS_MOTOR_BRIDGE_WATCHDOG_TIMEOUT_MS": "80"}
CUT_S = 2.0  # shorter than Zenoh's lease (10 s): the links survive it
LONG_CUT_S = 15.0  # longer: the sessions close and the clients must reconnect
RECOVERY_WATCH_S = 12.0
_LOG_TIME = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ")


def find_zenohd(given: str | None = None) -> str | None:
    if given:
        return given
    found = shutil.which("zenohd")
    if found:
        return found
    cargo = Path.home() / ".cargo" / "bin" / "zenohd"
    return str(cargo) if cargo.exists() else None


class Deployment:
    """The namespaces, certificates, configs and processes of one run under ``work``."""

    def __init__(self, work: Path, zenohd: str) -> None:
        self.work = work
        self.zenohd = zenohd
        self.clinic = Clinic(HOSTS)
        self.tls = TestAuthority(work / "tls")
        self.logs = work / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.token = "therapist-" + os.urandom(16).hex()

    # --- configs ---------------------------------------------------------------------------

    def endpoint(self, host: str) -> str:
        return f"tls/{self.clinic.router_address(host)}:{ZENOH_PORT}"

    def router_config(self) -> Path:
        addresses = tuple(self.clinic.router_address(host) for host in HOSTS)
        router = self.tls.issue("router", "orthosis-router", addresses=addresses)
        config = zenoh.Config.from_file(str(DEPLOY / "zenoh-router-clinic.json5"))
        config.insert_json5("listen/endpoints", json.dumps([f"tls/0.0.0.0:{ZENOH_PORT}"]))
        tls = {
            "root_ca_certificate": str(self.tls.certificate),
            "listen_certificate": str(router.certificate),
            "listen_private_key": str(router.key),
        }
        for name, value in tls.items():
            config.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
        return self._write("router.json5", config)

    def client_config(self, name: str, host: str, issued: Issued | None) -> Path:
        """The deploy file's client config, for ``host``'s link, with ``issued`` (or no
        client certificate at all)."""
        config = zenoh.Config.from_file(str(DEPLOY / "zenoh-client-service.json5"))
        config.insert_json5("connect/endpoints", json.dumps([self.endpoint(host)]))
        config.insert_json5(
            "transport/link/tls/root_ca_certificate", json.dumps(str(self.tls.certificate))
        )
        if issued is None:  # plain TLS: the router asks for a certificate it does not get
            config.insert_json5(
                "transport/link/tls",
                json.dumps({"root_ca_certificate": str(self.tls.certificate)}),
            )
        else:
            config.insert_json5(
                "transport/link/tls/connect_certificate", json.dumps(str(issued.certificate))
            )
            config.insert_json5(
                "transport/link/tls/connect_private_key", json.dumps(str(issued.key))
            )
        return self._write(f"{name}.json5", config)

    def _write(self, name: str, config: zenoh.Config) -> Path:
        path = self.work / name
        path.write_text(str(config))
        path.chmod(0o600)
        return path

    # --- processes -------------------------------------------------------------------------

    def service(
        self, host: str, name: str, config: Path, *arguments: str, env: dict[str, str] | None = None
    ) -> None:
        argv = [
            sys.executable, "-m", f"orthosis_services.{name}",
            "--mode", "client", "--connect", self.endpoint(host), "--zenoh-config", str(config),
            "--device", DEVICE, *arguments,
        ]  # fmt: skip
        with (self.logs / f"{name}.log").open("ab") as log:  # the child keeps its own copy
            self.clinic.run(host, argv, log=log, env={**_clean_environment(), **(env or {})})

    def probe(self, host: str, *arguments: str, timeout_s: float = 90.0) -> dict[str, Any]:
        argv = [sys.executable, "-m", "tests.deployment.probe", *arguments]
        output = self.clinic.output_of(host, argv, timeout_s=timeout_s)
        answer: dict[str, Any] = json.loads(output.strip().splitlines()[-1])
        return answer

    def wait_ready(self, monitor: Path, services: Sequence[str]) -> None:
        answer = self.probe("monitor", "ready", str(monitor), DEVICE, ",".join(services))
        if not answer["ready"]:
            raise RuntimeError(f"not ready: {answer['error']}; logs in {self.logs}")

    def start(self) -> dict[str, Path]:
        """Every machine, in the order ``orthosis up`` uses; the clients' configs."""
        self.clinic.build()
        with (self.logs / "zenohd.log").open("ab") as log:
            self.clinic.run("router", [self.zenohd, "-c", str(self.router_config())], log=log)
        service = self.tls.issue("service", "orthosis-service")
        control = self.tls.issue("control", "orthosis-control")
        monitor = self.tls.issue("monitor", "orthosis-monitor")
        configs = {
            "device": self.client_config("device-service", "device", service),
            "compute": self.client_config("compute-service", "compute", service),
            "control": self.client_config("control", "control", control),
            "monitor": self.client_config("monitor", "monitor", monitor),
        }
        (self.work / "models").mkdir()
        model = train_default_model(self.work / "models", seed=0)
        ports = self.work / "ports"
        port = ["--port", str(ports / f"{DEVICE}.tty")]
        self.service("device", "device_emulator", configs["device"], "--port-dir", str(ports))
        for name in ("standardiser", "inference", "oracle"):
            self.service("compute", name, configs["compute"], "--model", str(model.path))
        self.service(
            "compute", "recorder", configs["compute"], "--directory", str(self.work / "rec")
        )
        self.service(
            "device", "motor_bridge", configs["device"],
            "--model-version", str(model.version), "--motor", "serial", *port,
            env=DEVICE_HOST_BRIDGE,
        )  # fmt: skip
        self.start_control_plane(configs["control"])
        self.wait_ready(configs["monitor"], [*DEVICE_SERVICES, *COMPUTE_SERVICES, "control_plane"])
        self.service("device", "gateway", configs["device"], "--source", "serial", *port)
        self.wait_ready(configs["monitor"], ["gateway"])
        return configs

    def start_control_plane(self, config: Path) -> None:
        address = self.clinic.address("control")
        https = self.tls.issue("https", "orthosis-control-plane", addresses=(address,))
        tokens = self.work / "tokens"
        tokens.write_text(f"therapist clinician {self.token}\n")
        tokens.chmod(0o600)
        self.service(
            "control", "control_plane", config,
            "--host", address, "--port", str(HTTPS_PORT),
            "--tls-certificate", str(https.certificate), "--tls-key", str(https.key),
            "--database", str(self.work / "control-plane.sqlite3"),
            "--tokens-file", str(tokens),
        )  # fmt: skip

    @property
    def control_url(self) -> str:
        return f"https://{self.clinic.address('control')}:{HTTPS_PORT}"

    def close(self) -> None:
        self.clinic.close()


def _clean_environment() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith("ORTHOSIS_")}


# --- the measurements ----------------------------------------------------------------------


def refused_clients(deployment: Deployment) -> dict[str, bool]:
    """Which bad clients the router refused (True: refused)."""
    stranger = TestAuthority(deployment.work / "stranger-tls", name="a stranger's CA")
    forged = stranger.issue("service", "orthosis-service")
    expired = deployment.tls.issue("expired", "orthosis-service", expired=True)
    bad = {
        "no client certificate": deployment.client_config("no-certificate", "monitor", None),
        "another CA's certificate": deployment.client_config("stranger", "monitor", forged),
        "an expired certificate": deployment.client_config("expired", "monitor", expired),
    }
    return {
        what: not deployment.probe("monitor", "connect", str(path))["connected"]
        for what, path in bad.items()
    }


def link_cut(deployment: Deployment, monitor: Path, cut_s: float) -> dict[str, Any]:
    """Cut the device host's link for ``cut_s``, then restore it: when did the motor bridge
    hold (its own log, on the device side), and when did classifier commands come back."""
    argv = [
        sys.executable, "-m", "tests.deployment.probe", "commands", str(monitor), DEVICE,
        str(1.0 + cut_s + RECOVERY_WATCH_S),
    ]  # fmt: skip
    watcher = deployment.clinic.run("monitor", argv)
    assert watcher.stdout is not None
    watcher.stdout.readline()  # {"ready": true}
    time.sleep(1.0)
    cut_at = time.time()
    deployment.clinic.cut("device")
    time.sleep(cut_s)
    restored_at = time.time()
    deployment.clinic.restore("device")
    output, _ = watcher.communicate(timeout=cut_s + RECOVERY_WATCH_S + 60)
    received = json.loads(output.decode().strip().splitlines()[-1])["commands"]
    holds = [
        at for at in _log_times(deployment.logs / "motor_bridge.log", "watchdog_hold")
        if at >= cut_at
    ]  # fmt: skip
    back = [at for at, source in received if source == "classifier" and at > restored_at]
    return {
        "hold_after_link_cut_ms": (holds[0] - cut_at) * 1e3 if holds else None,
        "recovered_after_link_restore_s": back[0] - restored_at if back else None,
        "commands_before_cut": sum(1 for at, _ in received if at < cut_at),
    }


def _log_times(path: Path, marker: str) -> list[float]:
    """Wall times of the log lines that contain ``marker`` (the logging default format)."""
    times = []
    for line in path.read_text(errors="replace").splitlines():
        match = _LOG_TIME.match(line)
        if match and marker in line:
            stamp = datetime.datetime.strptime(match[1], "%Y-%m-%d %H:%M:%S,%f")
            times.append(stamp.timestamp())
    return times


def run_clinic(work: Path, zenohd: str) -> dict[str, Any]:
    deployment = Deployment(work, zenohd)
    try:
        configs = deployment.start()
        monitor = str(configs["monitor"])
        time.sleep(2.0)  # past the start-up transients
        watched = deployment.probe("monitor", "watch", monitor, DEVICE, "5")
        refused = refused_clients(deployment)
        without_certificate = deployment.client_config("flood", "monitor", None)
        flood = deployment.probe(
            "monitor", "flood", str(without_certificate),
            deployment.clinic.router_address("monitor"), str(ZENOH_PORT),
        )  # fmt: skip
        after_flood = deployment.probe("monitor", "watch", monitor, DEVICE, "3")
        forged = deployment.probe("monitor", "forge", monitor, DEVICE)
        change = deployment.probe(
            "control", "threshold", deployment.control_url, str(deployment.tls.certificate),
            deployment.token, DEVICE,
        )  # fmt: skip
        cut = link_cut(deployment, configs["monitor"], CUT_S)
        long_cut = link_cut(deployment, configs["monitor"], LONG_CUT_S)
    finally:
        deployment.close()
    applied = change["after"]["applied_version"]
    return {
        "monitor_intent_hz": watched["hz"]["intent"],
        "monitor_hz": watched["hz"],
        "unauthenticated_connect_refused": all(refused.values()),
        "refused": refused,
        "flood": flood,
        "monitor_hz_after_flood": after_flood["hz"],
        "monitor_writes_denied": forged["let_through"] == []
        and forged["command_sources"] == ["classifier"],
        "forged": forged,
        "threshold_change": {
            "status": change["status"],
            "applied_version": applied,
            "applied_by_inference": change["status"] == 200
            and applied == change["answer"]["config_version"],
            "plain_http_refused": change["plain_http_refused"],
        },
        **cut,
        "long_cut": long_cut,
        "end_to_end_p50_ms": watched["end_to_end_p50_ms"],
        "end_to_end_p99_ms": watched["end_to_end_p99_ms"],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.deployment.clinic")
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the figures here")
    parser.add_argument("--zenohd", metavar="PATH", help="the zenohd binary (default: PATH)")
    args = parser.parse_args(argv)
    zenohd = find_zenohd(args.zenohd)
    if zenohd is None:
        print("no zenohd: cargo install zenohd --version 1.10.2 --locked", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="orthosis-clinic-") as work:
        figures = run_clinic(Path(work), zenohd)
    text = json.dumps(figures, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
