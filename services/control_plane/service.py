"""The control plane as a service like the others: ``serve(session, stop)`` runs uvicorn on
the FastAPI app in a thread of its own until ``stop`` is set, then shuts it down cleanly."""

from __future__ import annotations

import logging
import threading

import uvicorn
import zenoh

from orthosis_services.bus import Presence
from orthosis_services.bus.systemd_notify import LIVENESS
from orthosis_services.control_plane.app import create_app
from orthosis_services.control_plane.auth import TokenRegistry
from orthosis_services.control_plane.errors import ControlPlaneError
from orthosis_services.control_plane.pipeline_link import SERVICE
from orthosis_services.control_plane.settings import ControlPlaneSettings

logger = logging.getLogger(__name__)

SERVER_POLL_S = 0.2


async def _beat() -> None:
    LIVENESS.beat()


class ControlPlane:
    """Receives an open session and the checked token registry; ``serve`` blocks."""

    def __init__(
        self, session: zenoh.Session, settings: ControlPlaneSettings, registry: TokenRegistry
    ) -> None:
        self._session = session
        self._settings = settings
        self._registry = registry

    def serve(self, stop: threading.Event) -> None:
        settings = self._settings
        app = create_app(settings, self._session, registry=self._registry)
        server = uvicorn.Server(
            uvicorn.Config(
                app,
                host=settings.host,
                port=settings.port,
                ssl_certfile=settings.tls_certificate,
                ssl_keyfile=settings.tls_key,
                log_level=settings.log_level.lower(),
                access_log=settings.log_level == "DEBUG",
                lifespan="on",
                # Streams end within a poll of the link stopping; do not wait longer.
                timeout_graceful_shutdown=5,
                # Called by uvicorn's event loop about once a second (timeout 0): beats come
                # from the loop that answers HTTP, and stop when it is stuck.
                callback_notify=_beat,
                timeout_notify=0,
            )
        )
        # Not the main thread: uvicorn leaves signal handling to run_service.
        thread = threading.Thread(target=server.run, name="control-plane http", daemon=True)
        thread.start()
        presence: Presence | None = None
        while not stop.wait(SERVER_POLL_S):
            if not thread.is_alive():
                break
            if server.started and presence is None:
                # Ready means "answers HTTP": the launcher waits for these tokens.
                presence = Presence(self._session, SERVICE, settings.devices)
                LIVENESS.serving()
                logger.info(
                    "%s listening on %s://%s:%d",
                    SERVICE, settings.scheme, settings.host, settings.port,
                )  # fmt: skip
        if presence is not None:
            presence.close()
        server.should_exit = True
        thread.join(10.0)
        if not server.started:
            raise ControlPlaneError(
                f"the HTTP server did not start on {settings.host}:{settings.port} (port in use?)"
            )
