"""The OpenAPI schema against the live control plane with the real services up: schemathesis
generates requests for every operation (authenticated as a therapist) and checks that no
answer is a 5xx and that every answer matches what the schema declares (status codes,
content types, bodies)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx

from tests.integration.conftest import StartService
from tests.integration.control_plane_harness import (
    DEVICE,
    THERAPIST_TOKEN,
    StartControlPlane,
    start_pipeline,
)
from tests.integration.test_control_plane_config import wait_for_device

SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")
CHECKS = ",".join(
    ["not_a_server_error", "status_code_conformance", "content_type_conformance",
     "response_schema_conformance"]
)  # fmt: skip
EXAMPLES_PER_OPERATION = 50


def test_schemathesis_finds_no_server_error_and_no_schema_violation(
    start_service: StartService,
    start_control_plane: StartControlPlane,
    model_path: Path,
    tmp_path: Path,
) -> None:
    start_pipeline(start_service, model_path, with_gateway=False)
    control_plane = start_control_plane("--ack-timeout-s", "5")
    wait_for_device(control_plane, {"inference", "oracle"})
    schema = httpx.get(f"{control_plane.base_url}/openapi.json", timeout=10.0).json()
    # Every operation declares its errors, and every protected one its bearer scheme.
    for path, operations in schema["paths"].items():
        for method, operation in operations.items():
            if path != "/api/health":
                assert "401" in operation["responses"], (method, path)
            if method != "get" and path != "/api/health":
                assert "403" in operation["responses"], (method, path)
    # Fixed to the running device, so that requests reach the pipeline (unknown devices are
    # tried in test_control_plane_config).
    config = tmp_path / "schemathesis.toml"
    config.write_text(f'[parameters]\n"path.device" = "{DEVICE}"\n')
    command = [
        str(SCHEMATHESIS), "--config-file", str(config), "run",
        f"{control_plane.base_url}/openapi.json",
        "--header", f"Authorization: Bearer {THERAPIST_TOKEN}",
        "--checks", CHECKS, "--max-examples", str(EXAMPLES_PER_OPERATION),
        "--phases", "examples,coverage,fuzzing",
        # The stream never ends by itself: it is tested in test_control_plane_stream.
        "--exclude-path-regex", "/stream$",
        "--workers", "1", "--seed", "1", "--no-color", "--request-timeout", "30",
        "--generation-database", "none",  # no .schemathesis/ left in the working directory
    ]  # fmt: skip
    run = subprocess.run(
        command,
        cwd=tmp_path,  # whatever schemathesis writes stays out of the repository
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )
    print(run.stdout[-1500:])  # the summary: operations, phases, test cases generated
    assert run.returncode == 0, f"{run.stdout}\n{run.stderr}\n{control_plane.service.log()[-4000:]}"
