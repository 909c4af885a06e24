"""Liveness/readiness route (the only route that needs no token)."""

from __future__ import annotations

from fastapi import Request

from backend.api.strict import strict_router

router = strict_router(tags=["health"])


@router.get("/api/health", operation_id="health",
            summary="Liveness and database check")
def health(request: Request) -> dict[str, object]:
    """`ok` when the server is up and its database answers."""
    store = request.app.state.store
    return {"status": "ok", "schema_version": store.database.schema_version}
