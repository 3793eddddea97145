"""The control plane's last resort for a bug: an exception no handler declares is answered as
a JSON 500 naming it and logged with its traceback (a real uvicorn server on a free port)."""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Iterator

import httpx
import pytest
import uvicorn
from fastapi import FastAPI

from orthosis_services.control_plane.app import UnexpectedErrorAnswer

START_TIMEOUT_S = 30.0


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


@pytest.fixture
def base_url() -> Iterator[str]:
    app = FastAPI()
    app.add_middleware(UnexpectedErrorAnswer)

    @app.get("/broken")
    def broken() -> dict[str, str]:
        return {"watchdog": {"classifier": "ok"}["calibration"]}  # the KeyError of the bug

    @app.get("/fine")
    def fine() -> dict[str, str]:
        return {"watchdog": "ok"}

    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=port, log_config=None, lifespan="off")
    )
    thread = threading.Thread(target=server.run, name="test http", daemon=True)
    thread.start()
    deadline = time.monotonic() + START_TIMEOUT_S
    while not server.started:
        assert thread.is_alive(), "the server stopped while starting"
        assert time.monotonic() < deadline, "the server did not start"
        time.sleep(0.02)  # polling a starting server with a deadline, not synchronisation
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(10.0)


def test_an_unexpected_error_is_a_json_500_naming_it_and_its_traceback_is_logged(
    base_url: str, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.ERROR, logger="orthosis_services.control_plane.app"):
        answer = httpx.get(f"{base_url}/broken", timeout=10.0)
    assert answer.status_code == 500
    detail = answer.json()["detail"]
    assert "KeyError" in detail
    assert "calibration" in detail
    logged = [r for r in caplog.records if r.name == "orthosis_services.control_plane.app"]
    assert len(logged) == 1
    assert "GET /broken" in logged[0].getMessage()
    assert logged[0].exc_info is not None
    assert logged[0].exc_info[0] is KeyError
    # Nothing else is touched: the next request is answered as ever.
    assert httpx.get(f"{base_url}/fine", timeout=10.0).json() == {"watchdog": "ok"}
