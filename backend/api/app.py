"""The FastAPI application: REST API, dashboard and studio pages, OpenAPI docs at /docs.

`create_app(settings)` builds the app for one database; `serve` runs it with uvicorn.
"""

from __future__ import annotations

import gc
import logging
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI

from backend.api import errors
from backend.api.limits import MULTIPART_SLACK_BYTES, BodyLimitMiddleware
from backend.api.routes import (
    access,
    datasets,
    demos,
    docs,
    experiments,
    health,
    pages,
    policies,
    run_records,
    runs,
    studio_assets,
    studio_sockets,
    workers,
)
from backend.api.routes import settings as settings_routes
from backend.api.routes import studio as studio_routes
from backend.api.strict import FiniteJSONResponse
from backend.api.videos import DemoVideoCache
from backend.core.config import Settings
from backend.store import Store

log = logging.getLogger(__name__)

API_DESCRIPTION = """
DexStudio serves demonstrations of dexterous manipulation with the Adroit hand (relocate,
door, hammer, pen), runs training jobs on them (BC, DAPG, AIRL with the thesis's extensions,
GAIL) and serves the results.

Every group of settings has one JSON schema (type, default, description, range or choices per
field), served for the forms that take it: `GET /api/algorithms` the algorithms' configs (a
run's `config`), `GET /api/settings` a task's settings (a run's `task_overrides`, with each
task's defaults), the PSO settings (a studio session's `pso`) and a studio session's own
settings (its task, input and control-mode choices). A value outside them is
refused with a 422 naming the field and the value.
"""


PUBLIC_OPERATIONS = frozenset({"health"})


def _openapi_with_bearer(app: FastAPI) -> dict[str, Any]:
    """FastAPI's schema plus the bearer token scheme every route but the health check needs
    (the auth dependency is ours, so FastAPI cannot see it): Swagger UI's Authorize button
    then sends `Authorization: Bearer <token>` with each call it makes."""
    if app.openapi_schema is None:
        from fastapi.openapi.utils import get_openapi

        schema = get_openapi(title=app.title, version=app.version,
                             description=app.description, routes=app.routes)
        schema.setdefault("components", {})["securitySchemes"] = {"bearer": {
            "type": "http", "scheme": "bearer",
            "description": "an API token: `dexstudio tokens create --role ROLE --name NAME`"}}
        schema["security"] = [{"bearer": []}]
        for item in schema.get("paths", {}).values():
            for operation in item.values():
                if isinstance(operation, dict) and operation.get("operationId") in PUBLIC_OPERATIONS:
                    operation["security"] = []
        app.openapi_schema = schema
    return app.openapi_schema


def create_app(settings: Settings | None = None, *, worker_pool: Any | None = None) -> FastAPI:
    """The app for `settings`; a `worker_pool` (with start()/stop()) lives as long as the app
    — stopped in the lifespan, because uvicorn re-raises SIGTERM after its shutdown and code
    after `uvicorn.run` would never run."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.store = Store.open(settings.db, busy_timeout_s=settings.busy_timeout_s)
        log.info("DexStudio API on %s (database %s)", f"http://{settings.host}:{settings.port}",
                 settings.db)
        studio_routes.start_studio(app)
        if worker_pool is not None:
            worker_pool.start()
        # Everything imported and built so far (torch, MuJoCo, viser, the app: ~230k
        # objects) lives as long as the process. Frozen, the cyclic collector stops
        # re-scanning it: a full collection took ~60 ms of held GIL, a stall for every
        # request in flight (load benchmark p99 ~300 → ~240 ms).
        gc.collect()
        gc.freeze()
        try:
            yield
        finally:
            if worker_pool is not None:
                worker_pool.stop()
            studio_routes.stop_studio(app)
            app.state.store.close()

    # Docs are served by routes/docs.py (self-hosted Swagger UI, behind a token).
    app = FastAPI(title="DexStudio", version="0.1.0", description=API_DESCRIPTION,
                  lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None,
                  default_response_class=FiniteJSONResponse)
    app.openapi = lambda: _openapi_with_bearer(app)  # type: ignore[method-assign]
    app.state.settings = settings
    app.state.worker_pool = worker_pool
    app.state.demo_videos = DemoVideoCache(settings.artifacts_dir / "videos")
    errors.install(app)
    # Oversize and unauthenticated uploads are refused before their body is read.
    app.add_middleware(BodyLimitMiddleware, max_bytes=int(settings.max_upload_mb * 1024 * 1024)
                       + MULTIPART_SLACK_BYTES)
    app.include_router(health.router)
    app.include_router(docs.router)
    app.include_router(access.router)
    app.include_router(demos.router)
    app.include_router(datasets.router)
    app.include_router(run_records.router)
    app.include_router(runs.router)
    app.include_router(experiments.router)
    app.include_router(policies.router)
    app.include_router(workers.router)
    app.include_router(settings_routes.router)
    app.include_router(pages.router)
    app.include_router(studio_routes.router)
    app.include_router(studio_assets.router)
    app.include_router(studio_sockets.router)
    return app
