"""The FastAPI application: routes under ``/api``, the web page at ``/``. ``create_app`` wires
settings, the open Zenoh session, the database and the pipeline link; nothing runs at import.
The link starts (declares its Zenoh entities) in the app's lifespan and stops with it."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import zenoh
from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException  # what FastAPI raises on an unparsable body
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from orthosis_services.control_plane.auth import TokenRegistry, build_registry
from orthosis_services.control_plane.body_limit import BodySizeLimit
from orthosis_services.control_plane.calibration import CalibrationDeps, Calibrations
from orthosis_services.control_plane.config_changes import ConfigChanges
from orthosis_services.control_plane.errors import (
    ChangeRejectedError,
    CorruptSnapshotError,
    DatabaseUnavailableError,
    ModelUnavailableError,
    NotAcknowledgedError,
    PublishFailedError,
    SnapshotNotFoundError,
    UnknownDeviceError,
)
from orthosis_services.control_plane.pipeline_link import PipelineLink
from orthosis_services.control_plane.routes.audit import audit_router
from orthosis_services.control_plane.routes.calibration import calibration_router
from orthosis_services.control_plane.routes.config import config_router
from orthosis_services.control_plane.routes.devices import devices_router
from orthosis_services.control_plane.routes.health import health_router
from orthosis_services.control_plane.routes.override import override_router
from orthosis_services.control_plane.routes.snapshots import snapshots_router
from orthosis_services.control_plane.routes.stream import stream_router
from orthosis_services.control_plane.routes.threshold_suggestion import (
    threshold_suggestion_router,
)
from orthosis_services.control_plane.settings import ControlPlaneSettings
from orthosis_services.control_plane.snapshots import Snapshots
from orthosis_services.control_plane.store import Store
from orthosis_services.control_plane.therapist_override import TherapistOverrides

logger = logging.getLogger(__name__)

# resolve(): in the strict editable install the modules are symlinks and static/ is not linked.
STATIC_DIRECTORY = Path(__file__).resolve().parent / "static"
API_VERSION = "1"


def create_app(
    settings: ControlPlaneSettings,
    session: zenoh.Session,
    *,
    registry: TokenRegistry | None = None,
) -> FastAPI:
    """The application. ``registry`` defaults to the tokens of ``settings`` (raising
    ``InsecureSecretError`` on weak ones outside development)."""
    if registry is None:
        registry = build_registry(
            settings.tokens_file, settings.tokens, development=settings.development
        )
    store = Store(settings.database)
    link = PipelineLink(session, store, settings)
    config_changes = ConfigChanges(store, link, ack_timeout_s=settings.ack_timeout_s)
    snapshots = Snapshots(store, link, settings)
    overrides = TherapistOverrides(session, store, link.board)
    calibrations = Calibrations(
        CalibrationDeps(
            session=session,
            save_and_deploy=snapshots.save_and_deploy,
            audit=snapshots.audit,
            present=link.board.services,
            keep_suggestion=store.add_threshold_suggestion,
        )
    )

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        link.start()
        try:
            yield
        finally:
            # First, while the bus and the database still work: a running calibration is
            # cancelled (its motor held by the bridge at once, its final cue given) rather
            # than dying with its daemon thread and leaving the bridge to time out.
            calibrations.close()
            # Likewise a held override is released rather than left to nobody (see
            # docs/control-plane.md: what happens when the holder goes away).
            overrides.close()
            link.close()
            store.close()

    app = FastAPI(
        title="orthosis control plane",
        version=API_VERSION,
        description="Therapists tune thresholds, manage model snapshots, calibrate and hold "
        "the override; monitors watch. Every call needs `Authorization: Bearer <token>`.",
        lifespan=lifespan,
    )
    app.state.token_registry = registry
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(settings.cors_origins),
            allow_methods=["GET", "PUT", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
        )
    _add_error_handlers(app)
    app.add_middleware(UnexpectedErrorAnswer)
    # Outermost: an oversized body is refused before anything reads it.
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    app.include_router(health_router(), prefix="/api")
    app.include_router(devices_router(link, store, overrides), prefix="/api")
    app.include_router(config_router(link, config_changes), prefix="/api")
    app.include_router(threshold_suggestion_router(link, store), prefix="/api")
    app.include_router(snapshots_router(link, snapshots, store), prefix="/api")
    app.include_router(audit_router(store), prefix="/api")
    app.include_router(stream_router(link), prefix="/api")
    app.include_router(calibration_router(calibrations), prefix="/api")
    app.include_router(override_router(link, overrides), prefix="/api")
    # Last: the page at "/" must not shadow any /api route.
    app.mount("/", StaticFiles(directory=STATIC_DIRECTORY, html=True), name="page")
    return app


_UNPARSABLE_BODY = "There was an error parsing the body"  # FastAPI's text, e.g. for non-UTF-8


def _add_error_handlers(app: FastAPI) -> None:
    """Our errors → clear 4xx/5xx answers (each route declares the ones it can give)."""

    async def unparsable_body(request: Request, error: Exception) -> Response:
        # A body that is not even text is as invalid as bad JSON: the same declared 422.
        if isinstance(error, HTTPException) and error.detail == _UNPARSABLE_BODY:
            invalid = {"type": "json_invalid", "loc": ["body"], "input": None,
                       "msg": "the body is not UTF-8 JSON"}  # fmt: skip
            return JSONResponse({"detail": [invalid]}, status_code=422)
        assert isinstance(error, HTTPException)
        return await http_exception_handler(request, error)

    app.add_exception_handler(HTTPException, unparsable_body)
    statuses: dict[type[Exception], int] = {
        UnknownDeviceError: 404,
        SnapshotNotFoundError: 404,
        CorruptSnapshotError: 409,
        ChangeRejectedError: 409,
        ModelUnavailableError: 502,
        PublishFailedError: 502,
        NotAcknowledgedError: 504,
    }
    for error_type, code in statuses.items():

        async def handle(_request: Request, error: Exception, code: int = code) -> JSONResponse:
            return JSONResponse({"detail": str(error)}, status_code=code)

        app.add_exception_handler(error_type, handle)

    async def database_unavailable(_request: Request, error: Exception) -> JSONResponse:
        # Locked or read-only: nothing was changed and a retry may succeed (503, not 500).
        return JSONResponse({"detail": str(error)}, status_code=503, headers={"Retry-After": "1"})

    app.add_exception_handler(DatabaseUnavailableError, database_unavailable)


class UnexpectedErrorAnswer:
    """ASGI middleware, the last resort: an exception that no handler maps to a declared answer
    (a bug) is logged with its traceback and answered as a JSON 500 naming it, rather than
    Starlette's bare "Internal Server Error" with the cause in no log of ours."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def sending(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive, sending)
        except Exception as error:
            if started:
                raise  # too late to answer (a stream): the server logs it and drops the connection
            logger.exception("%s %s failed unexpectedly", scope.get("method"), scope.get("path"))
            detail = (
                f"internal error of the control plane ({type(error).__name__}: {error}); "
                "its traceback is in the control plane's log"
            )
            await JSONResponse({"detail": detail}, status_code=500)(scope, receive, send)
