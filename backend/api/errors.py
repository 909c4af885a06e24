"""Error responses: clear JSON naming the offending field, never a stack trace.

Validation errors use FastAPI's shape — `{"detail": [{"loc": [...], "msg": ..., "type": ...}]}`
— whether pydantic or our own checks raised them; other errors are `{"detail": "message"}`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from backend.core.settings_model import ConfigError
from backend.store import NotFound, RunStateError, StoreError
from backend.store.demos import DemoInUse, DemoValidationError
from backend.store.formats import FormatError

log = logging.getLogger(__name__)


def invalid(loc: Sequence[str | int], message: str, kind: str = "value_error") -> HTTPException:
    """A 422 naming the field at `loc` (e.g. ("body", "config", "step_size"))."""
    return HTTPException(status_code=422, detail=[{"loc": list(loc), "msg": message, "type": kind}])


def config_error_loc(exc: ConfigError, prefix: Sequence[str]) -> list[str]:
    """Where a ConfigError points: the field it names (dotted into nested settings), else the
    settings object itself."""
    return [*prefix, *exc.field.split(".")] if exc.field else list(prefix)


_MAX_ECHO_CHARS = 200


def _echo(value: Any) -> Any:
    """A rejected input as safe JSON: FastAPI's own handler answers 500 when the input is
    non-UTF-8 bytes (a binary body on a JSON route) or a non-finite float (JSON cannot hold
    NaN); long inputs are cut so that an error never mirrors a whole upload."""
    if isinstance(value, bytes):
        return f"<{len(value)} bytes>"
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, str):
        return value if len(value) <= _MAX_ECHO_CHARS else value[:_MAX_ECHO_CHARS] + "…"
    if isinstance(value, dict):
        return {str(k): _echo(v) for k, v in list(value.items())[:50]}
    if isinstance(value, list | tuple):
        return [_echo(v) for v in list(value)[:50]]
    if value is None or isinstance(value, bool | int | float):
        return value
    try:
        return _echo(jsonable_encoder(value))
    except (TypeError, ValueError):
        return str(value)[:_MAX_ECHO_CHARS]


_MAX_MESSAGE_CHARS = 1000
_MAX_ERRORS = 20


def cut_message(text: Any) -> str:
    """An error message of at most _MAX_MESSAGE_CHARS: messages quote the bad value, and a
    value may be a megabyte long (a selector, 200,000 unknown config keys)."""
    text = str(text)
    if len(text) <= _MAX_MESSAGE_CHARS:
        return text
    return f"{text[:_MAX_MESSAGE_CHARS]}… ({len(text)} characters in all)"


def validation_errors(errors: Sequence[Any]) -> list[dict[str, Any]]:
    """pydantic/FastAPI validation errors as `{"loc", "msg", "type"[, "input", "ctx"]}`,
    at most _MAX_ERRORS of them (a list of 10,000 bad items is not answered item by item)."""
    out = []
    for error in list(errors)[:_MAX_ERRORS]:
        item: dict[str, Any] = {"loc": [str(p)[:_MAX_ECHO_CHARS] if not isinstance(p, int) else p
                                        for p in list(error.get("loc", ()))[:20]],
                                "msg": cut_message(error.get("msg", "invalid value")),
                                "type": str(error.get("type", "value_error"))}
        if "input" in error:
            item["input"] = _echo(error["input"])
        if error.get("ctx"):
            item["ctx"] = _echo(error["ctx"])
        out.append(item)
    return out


def install(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def request_invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": validation_errors(exc.errors())})

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
        detail = exc.detail
        if isinstance(detail, list):
            detail = validation_errors(detail)
        elif detail is not None:
            detail = cut_message(detail)
        if exc.status_code in (204, 304):
            return Response(status_code=exc.status_code, headers=exc.headers)
        return JSONResponse(status_code=exc.status_code, content={"detail": detail},
                            headers=exc.headers)

    @app.exception_handler(NotFound)
    async def not_found(request: Request, exc: NotFound) -> JSONResponse:
        return JSONResponse(status_code=404, content={"detail": cut_message(exc)})

    @app.exception_handler(RunStateError)
    async def conflict(request: Request, exc: RunStateError) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": cut_message(exc)})

    @app.exception_handler(DemoInUse)
    async def demo_in_use(request: Request, exc: DemoInUse) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": cut_message(exc)})

    @app.exception_handler(DemoValidationError)
    async def demo_invalid(request: Request, exc: DemoValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": [
            {"loc": ["body"], "msg": cut_message(exc), "type": "value_error"}]})

    @app.exception_handler(FormatError)
    async def bad_file(request: Request, exc: FormatError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": [
            {"loc": ["body", "file"], "msg": cut_message(exc), "type": "value_error"}]})

    @app.exception_handler(StoreError)
    async def store_unavailable(request: Request, exc: StoreError) -> JSONResponse:
        log.warning("store error on %s %s: %s", request.method, request.url.path, exc)
        return JSONResponse(status_code=503, content={"detail": cut_message(exc)},
                            headers={"Retry-After": "2"})

    @app.exception_handler(Exception)
    async def internal(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return JSONResponse(status_code=500, content={"detail": "internal server error"})
