"""``/audit``: the audit log, read-only."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from orthosis_services.control_plane.api_models import AuditView
from orthosis_services.control_plane.auth import READ_ERRORS, ReaderDep
from orthosis_services.control_plane.store import Store


def audit_router(store: Store) -> APIRouter:
    router = APIRouter(tags=["audit"], responses=READ_ERRORS)

    @router.get("/audit", summary="Every change: who, when, what, before and after; oldest first")
    def get_audit(
        _who: ReaderDep,
        device: Annotated[str | None, Query(max_length=64)] = None,
        after_id: Annotated[int, Query(ge=0, le=2**62, description="entries after this id")] = 0,
        limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    ) -> list[AuditView]:
        rows = store.audit_entries(device=device, after_id=after_id, limit=limit)
        return [AuditView(**vars(row)) for row in rows]

    return router
