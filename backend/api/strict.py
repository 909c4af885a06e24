"""Input rules every route shares, applied before a handler sees the request.

- **JSON bodies** are parsed with `backend.core.strict_json.strict_loads`: `NaN`,
  `Infinity`, float overflow (`1e309`) and integers beyond int64 (`2**63`) get a 422 naming
  the value.
- **A scalar query parameter given twice** (`?dry_run=true&dry_run=false`) is refused with a
  422: which value "wins" is a framework detail a caller should not rely on. Parameters
  declared as lists are repeatable.

- **JSON responses** never hold NaN (`FiniteJSONResponse`, the app's default response class).

Every router is an `APIRouter(route_class=StrictRoute)` (`strict_router`); a test checks that
every route of the app is one.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Coroutine, Iterator
from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi._compat.shared import field_annotation_is_sequence
from fastapi.dependencies.models import Dependant
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute

from backend.core.strict_json import StrictJSONError, strict_loads


class StrictJSONRequest(Request):
    """A request whose JSON body was parsed by `strict_loads` before the handler ran."""

    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            self._json = strict_loads(await self.body())
        return self._json


def _is_json(content_type: str | None) -> bool:
    if not content_type:
        return True  # FastAPI reads a body without a content type as JSON
    media = content_type.split(";", 1)[0].strip().lower()
    return media == "application/json" or media.endswith("+json")


async def _parse_strictly(request: StrictJSONRequest) -> None:
    """Parse a JSON body now, so that a refused number is a 422 naming its field (FastAPI
    turns an error raised while it parses into a 400); malformed JSON is left to FastAPI's
    own error."""
    if not _is_json(request.headers.get("content-type")):
        return
    body = await request.body()
    if not body:
        return
    try:
        request._json = strict_loads(body)
    except StrictJSONError as exc:
        raise RequestValidationError([{"type": "value_error", "loc": ("body", *exc.path),
                                       "msg": exc.message}]) from None
    except ValueError:  # malformed JSON or bad UTF-8: FastAPI's json_invalid error
        pass


def _query_fields(dependant: Dependant) -> Iterator[Any]:
    yield from dependant.query_params
    for sub in dependant.dependencies:
        yield from _query_fields(sub)


def scalar_query_names(dependant: Dependant) -> frozenset[str]:
    """Names (aliases) of a route's query parameters that take one value."""
    return frozenset(field.alias for field in _query_fields(dependant)
                     if not field_annotation_is_sequence(field.field_info.annotation))


class StrictRoute(APIRoute):
    """An APIRoute with the module's input rules."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        scalars = scalar_query_names(self.dependant)

        async def strict_handler(request: Request) -> Response:
            repeated = sorted({name for name, _ in request.query_params.multi_items()
                               if name in scalars and len(request.query_params.getlist(name)) > 1})
            if repeated:
                raise RequestValidationError([{
                    "type": "value_error", "loc": ("query", name),
                    "msg": f"query parameter {name!r} given "
                           f"{len(request.query_params.getlist(name))} times; it takes one value",
                } for name in repeated])
            strict = StrictJSONRequest(request.scope, request.receive, request._send)
            await _parse_strictly(strict)
            return await handler(strict)

        return strict_handler


def strict_router(**kwargs: Any) -> APIRouter:
    """An APIRouter whose routes are StrictRoutes."""
    return APIRouter(route_class=StrictRoute, **kwargs)


def finite(value: Any) -> Any:
    """`value` with every non-finite float (NaN, ±inf) replaced by None, recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value


def finite_dumps(content: Any) -> str:
    """Strict JSON text of `content`, non-finite floats written as null (for routes that
    build their JSON themselves: metrics, reports, server-sent events)."""
    try:
        return json.dumps(content, allow_nan=False)
    except ValueError:
        return json.dumps(finite(content), allow_nan=False)


class FiniteJSONResponse(JSONResponse):
    """The app's default response: strict JSON always. A NaN that reached a response (a
    report over runs stored before non-finite input was refused, a metric nobody defined) is
    sent as null instead of failing the whole response with a 500."""

    def render(self, content: Any) -> bytes:
        try:
            return super().render(content)
        except ValueError:  # Starlette dumps with allow_nan=False
            return super().render(finite(content))
