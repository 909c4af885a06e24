"""The FastAPI application: REST API, dashboard and studio pages, OpenAPI docs at /docs.

`create_app(settings)` builds the app for one database; `serve` runs it with uvicorn.
"""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI

from backend.api import errors
from backend.api.routes import access, demos, health, policies, runs
from backend.core.config import Settings
from backend.store import Store

log = logging.getLogger(__name__)

API_DESCRIPTION = """
DexStudio serves demonstrations of dexterous manipulation with the Adroit hand (relocate,
door, hammer, pen), runs training jobs on them (BC, DAPG, AIRL with the thesis's extensions,
GAIL) and serves the results.
"""


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.store = Store.open(settings.db)
        log.info("DexStudio API on %s (database %s)", f"http://{settings.host}:{settings.port}",
                 settings.db)
        yield
        app.state.store.close()

    app = FastAPI(title="DexStudio", version="0.1.0", description=API_DESCRIPTION,
                  lifespan=lifespan)
    app.state.settings = settings
    errors.install(app)
    app.include_router(health.router)
    app.include_router(access.router)
    app.include_router(demos.router)
    app.include_router(runs.router)
    app.include_router(policies.router)
    return app
