"""Shared by the control-plane tests: a model trained on the simulated calibration, the real
pipeline services of one device, and the control plane as a real process (uvicorn on a free
loopback port, a temporary SQLite file, a tokens file), reached with a real HTTP client."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from orthosis.algorithm.algorithm_config import AlgorithmConfig, OracleSettings
from orthosis.algorithm.methods import train
from orthosis.model.model_file import save_model
from orthosis.sim.simulated_subject import calibration_recording
from tests.integration.conftest import ServiceProcess, StartService, free_port

DEVICE = "d1"
THERAPIST_TOKEN = "therapist-alice-9f8e7d6c5b4a3210"
OTHER_THERAPIST_TOKEN = "therapist-bob-0a1b2c3d4e5f6789"
MONITOR_TOKEN = "monitor-screen-5e4d3c2b1a098765"
HTTP_READY_TIMEOUT_S = 60.0
# A change waits for inference; on two shared cores give it room.
ACK_TIMEOUT_S = 20.0


def tokens_file(path: Path) -> Path:
    path.write_text(
        "# role name token\n"
        f"therapist alice {THERAPIST_TOKEN}\n"
        f"therapist bob {OTHER_THERAPIST_TOKEN}\n"
        f"monitor screen {MONITOR_TOKEN}\n"
    )
    return path


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture(scope="session")
def model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """DSSM-partial on the simulated abbreviated calibration (seed 0), with a small oracle
    pool so that the running oracle updates the model within seconds."""
    algorithm = AlgorithmConfig(oracle=OracleSettings(pool_size=20))
    model = train("dssm-partial", calibration_recording(0), seed=0, algorithm=algorithm)
    path = tmp_path_factory.mktemp("model") / "model.json"
    save_model(model, path)
    return path


def start_pipeline(
    start_service: StartService, model: Path, *, with_gateway: bool = True
) -> dict[str, ServiceProcess]:
    """Motor bridge, oracle, inference, standardiser and (last) the simulated gateway."""
    device, model_flag = ["--device", DEVICE], ["--model", str(model)]
    started = {
        "motor_bridge": start_service(
            "motor_bridge", "motor_bridge", [DEVICE], *device, "--model-version", "0"
        ),
        "oracle": start_service("oracle", "oracle", [DEVICE], *device, *model_flag),
        "inference": start_service("inference", "inference", [DEVICE], *device, *model_flag),
        "standardiser": start_service("standardiser", "standardiser", [DEVICE], *device,
                                      *model_flag),
    }  # fmt: skip
    if with_gateway:
        started["gateway"] = start_service(
            "gateway", "gateway", [DEVICE], *device, "--source", "simulated", "--pacing",
            "realtime",
        )  # fmt: skip
    return started


@dataclass
class ControlPlaneProcess:
    service: ServiceProcess
    base_url: str

    def client(self, token: str | None = THERAPIST_TOKEN) -> httpx.Client:
        headers = bearer(token) if token is not None else {}
        return httpx.Client(base_url=self.base_url, headers=headers, timeout=60.0)

    def wait_http(self) -> None:
        deadline = time.monotonic() + HTTP_READY_TIMEOUT_S
        while True:
            try:
                if httpx.get(f"{self.base_url}/api/health", timeout=2.0).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            code = self.service.process.poll()
            assert code is None, f"the control plane exited with {code}:\n{self.service.log()}"
            assert time.monotonic() < deadline, f"no HTTP within the timeout:\n{self.service.log()}"
            time.sleep(0.1)  # polling a port that is not open yet, not synchronisation

    def restart(self) -> None:
        self.service.restart()
        self.wait_http()


StartControlPlane = Callable[..., ControlPlaneProcess]


@pytest.fixture
def start_control_plane(start_service: StartService, tmp_path: Path) -> StartControlPlane:
    """``start_control_plane(*args)``: the control plane as a real process on a free port."""

    def start(*args: str, database: Path | None = None) -> ControlPlaneProcess:
        port = free_port()
        service = start_service(
            "control_plane", "control_plane", [],
            "--port", str(port),
            "--database", str(database or tmp_path / "control-plane.sqlite3"),
            "--tokens-file", str(tokens_file(tmp_path / "tokens.txt")),
            "--ack-timeout-s", str(ACK_TIMEOUT_S),
            *args,
        )  # fmt: skip
        control_plane = ControlPlaneProcess(service, f"http://127.0.0.1:{port}")
        control_plane.wait_http()
        return control_plane

    return start
