"""Error responses: clear JSON naming the offending field, never a stack trace.

Validation errors use FastAPI's shape — `{"detail": [{"loc": [...], "msg": ..., "type": ...}]}`
— whether pydantic or our own checks raised them; other errors are `{"detail": "message"}`.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence

from fastapi import FastAPI, HTTPException, Request
from fastapi.responses import JSONResponse

from backend.store import NotFound, RunStateError, StoreError
from backend.store.demos import DemoValidationError
from backend.store.formats import FormatError

log = logging.getLogger(__name__)


def invalid(loc: Sequence[str | int], message: str, kind: str = "value_error") -> HTTPException:
    """A 422 naming the field at `loc` (e.g. ("body", "config", "step_size"))."""
    return HTTPException(status_code=422, detail=[{"loc": list(loc), "msg": message, "type": kind}])


_CONFIG_FIELD = re.compile(r"^\w+Config\.(\w+)")
_UNKNOWN_FIELD = re.compile(r"setting(?:\(s\))?:? '(\w+)'")


def config_error_loc(message: str, prefix: Sequence[str]) -> list[str]:
    """Where a ConfigError points: the field it names, else the config object itself."""
    match = _CONFIG_FIELD.match(message) or _UNKNOWN_FIELD.search(message)
    return [*prefix, match.group(1)] if match else list(prefix)


def install(app: FastAPI) -> None:
    @app.exception_handler(NotFound)
    async def not_found(request: Request, exc: NotFound) -> JSONResponse:
        return JSONResponse(status_code=404, content={"detail": str(exc)})

    @app.exception_handler(RunStateError)
    async def conflict(request: Request, exc: RunStateError) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": str(exc)})

    @app.exception_handler(DemoValidationError)
    async def demo_invalid(request: Request, exc: DemoValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": [
            {"loc": ["body"], "msg": str(exc), "type": "value_error"}]})

    @app.exception_handler(FormatError)
    async def bad_file(request: Request, exc: FormatError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": [
            {"loc": ["body", "file"], "msg": str(exc), "type": "value_error"}]})

    @app.exception_handler(StoreError)
    async def store_unavailable(request: Request, exc: StoreError) -> JSONResponse:
        log.warning("store error on %s %s: %s", request.method, request.url.path, exc)
        return JSONResponse(status_code=503, content={"detail": str(exc)},
                            headers={"Retry-After": "2"})

    @app.exception_handler(Exception)
    async def internal(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return JSONResponse(status_code=500, content={"detail": "internal server error"})
