"""FastAPI dependencies: the store and settings of the app (auth is added in security)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Query, Request

from backend.core.config import Settings
from backend.store import Store
from backend.store.db import SQLITE_INT_MAX


# Coroutines on purpose: FastAPI runs a plain `def` dependency in the thread pool, one more
# thread hop per request for what is an attribute read.
async def get_store(request: Request) -> Store:
    return request.app.state.store


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


StoreDep = Annotated[Store, Depends(get_store)]
SettingsDep = Annotated[Settings, Depends(get_settings)]

#: Ids and counters from the URL, bounded to what SQLite can hold (a larger int used to reach
#: the database and fail there with a 500; now it is a 422 naming the parameter).
RowId = Annotated[int, Path(ge=0, le=SQLITE_INT_MAX, description="row id")]
QueryCount = Annotated[int, Query(ge=0, le=SQLITE_INT_MAX)]
