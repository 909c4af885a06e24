"""Authentication and roles for every route but health.

A request carries a token as `Authorization: Bearer dxs_…` (programs) or as the HttpOnly
`dex_session` cookie set by `/login?token=…` (browsers). Roles: demonstrator (studio, record
and upload demos, read demo metadata) < researcher (also runs, policies, downloads, editing
and deleting demos) < admin (also tokens).

Cookie-authenticated requests that change something must carry `X-CSRF-Token` equal to the
`dex_csrf` cookie (double submit; a cross-site page can neither read the cookie nor set the
header) and, when the browser sends an Origin, it must be this server's. With
`Settings.auth = False` every request acts as a local admin (development only).
"""

from __future__ import annotations

import contextlib
import secrets
import time
from dataclasses import dataclass
from typing import Annotated
from urllib.parse import urlsplit

from fastapi import Depends, HTTPException, Request, WebSocket, status
from fastapi.concurrency import run_in_threadpool

from backend.store.tokens import ROLES, role_rank

SESSION_COOKIE = "dex_session"
CSRF_COOKIE = "dex_csrf"
CSRF_HEADER = "x-csrf-token"
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
_TOUCH_INTERVAL_S = 60.0


@dataclass(frozen=True)
class Principal:
    """Who is calling."""

    name: str
    role: str
    token_id: int | None
    via: str  # bearer | cookie | disabled


_last_touch: dict[int, float] = {}


def _token_from(headers, cookies) -> tuple[str | None, str]:
    header = headers.get("authorization", "")
    if header:
        scheme, _, value = header.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip(), "bearer"
        return None, "bearer"
    cookie = cookies.get(SESSION_COOKIE)
    if cookie:
        return cookie, "cookie"
    return None, "none"


def _authenticate(app, headers, cookies) -> tuple[Principal | None, int | None]:
    """The principal of a request (None without a valid token) and the id of a token whose
    use is due to be recorded (None if not due). A read only: cheap enough for the event loop."""
    settings = app.state.settings
    if not settings.auth:
        return Principal(name="local", role="admin", token_id=None, via="disabled"), None
    token, via = _token_from(headers, cookies)
    if token is None:
        return None, None
    record = app.state.store.tokens.authenticate(token)
    if record is None:
        return None, None
    due = None
    now = time.monotonic()
    if now - _last_touch.get(record.id, -1e9) > _TOUCH_INTERVAL_S:
        _last_touch[record.id] = now
        due = record.id
    return Principal(name=record.name, role=record.role, token_id=record.id, via=via), due


def _touch(store, token_id: int) -> None:
    # Bookkeeping must never fail a request (e.g. a briefly locked database).
    with contextlib.suppress(Exception):
        store.tokens.touch(token_id)


def resolve(app, headers, cookies) -> Principal | None:
    """The principal of a request/websocket, or None if it presents no valid token."""
    principal, due = _authenticate(app, headers, cookies)
    if due is not None:
        _touch(app.state.store, due)
    return principal


async def resolve_async(app, headers, cookies) -> Principal | None:
    """`resolve` for coroutines: the token read runs on the event loop (a ~10 µs indexed
    SELECT; a thread hop costs more), the occasional last-used write in a worker thread."""
    principal, due = _authenticate(app, headers, cookies)
    if due is not None:
        await run_in_threadpool(_touch, app.state.store, due)
    return principal


def _same_origin(request: Request) -> bool:
    origin = request.headers.get("origin")
    if not origin:
        return True  # non-browser client, or a same-origin GET-like navigation
    host = request.headers.get("host", "")
    return urlsplit(origin).netloc == host


def check_csrf(request: Request, principal: Principal) -> None:
    if principal.via != "cookie" or request.method in SAFE_METHODS:
        return
    if not _same_origin(request):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "cross-site request refused")
    sent = request.headers.get(CSRF_HEADER, "")
    expected = request.cookies.get(CSRF_COOKIE, "")
    if not expected or not secrets.compare_digest(sent, expected):
        raise HTTPException(status.HTTP_403_FORBIDDEN,
                            f"missing or wrong {CSRF_HEADER} header for a cookie-authenticated change")


def require(role: str):
    """Dependency: a principal with at least `role` (401 without a valid token, 403 if the
    role is too low)."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}")

    # A coroutine, so FastAPI does not send every request through the thread pool once more
    # just to check its token (under load each hop costs GIL hand-offs and queueing).
    async def dependency(request: Request) -> Principal:
        principal = await resolve_async(request.app, request.headers, request.cookies)
        if principal is None:
            raise HTTPException(status.HTTP_401_UNAUTHORIZED, "a valid API token is required",
                                headers={"WWW-Authenticate": "Bearer"})
        if role_rank(principal.role) < role_rank(role):
            raise HTTPException(status.HTTP_403_FORBIDDEN,
                                f"this needs the {role} role; token {principal.name!r} is "
                                f"{principal.role}")
        check_csrf(request, principal)
        request.state.principal_name = principal.name
        request.state.principal = principal
        return principal

    dependency.__name__ = f"require_{role}"
    return dependency


async def websocket_principal(websocket: WebSocket, role: str) -> Principal | None:
    """Authenticate a websocket handshake (cookie, bearer header or `?token=`); closes the
    socket with 1008 (policy violation) and returns None if it is not allowed. Browser
    websockets are also checked for a same-origin Origin header (cross-site hijacking)."""
    headers = dict(websocket.headers)
    token = websocket.query_params.get("token")
    if token and "authorization" not in headers:
        headers["authorization"] = f"Bearer {token}"
    principal = await resolve_async(websocket.app, headers, websocket.cookies)
    origin = websocket.headers.get("origin")
    if principal is not None and principal.via == "cookie" and origin and \
            urlsplit(origin).netloc != websocket.headers.get("host", ""):
        principal = None
    if principal is None or role_rank(principal.role) < role_rank(role):
        await websocket.close(code=1008)
        return None
    return principal


Demonstrator = Annotated[Principal, Depends(require("demonstrator"))]
Researcher = Annotated[Principal, Depends(require("researcher"))]
Admin = Annotated[Principal, Depends(require("admin"))]
