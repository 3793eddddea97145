"""``/health``: unauthenticated liveness of the HTTP server, for the launcher and probes."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter
from pydantic import BaseModel


class Health(BaseModel):
    status: Literal["ok"] = "ok"


def health_router() -> APIRouter:
    router = APIRouter(tags=["health"])

    @router.get("/health", summary="The server is up (no token needed, tells nothing else)")
    def health() -> Health:
        return Health()

    return router
