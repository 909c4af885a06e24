"""Login by link (`/login?token=…`, as Jupyter does), logout, who-am-I, and token management."""

from __future__ import annotations

import html
import secrets
from typing import Literal
from urllib.parse import quote

from fastapi import Depends, Query, Request, Response, status
from fastapi.responses import HTMLResponse, RedirectResponse
from pydantic import BaseModel, ConfigDict, Field

from backend.api.auth import CSRF_COOKIE, SESSION_COOKIE, Principal, require, resolve
from backend.api.deps import RowId, StoreDep
from backend.api.strict import strict_router

router = strict_router(tags=["access"])

_LOGIN_FORM = """<!doctype html><html><head><meta charset="utf-8"><title>DexStudio login</title>
<link rel="stylesheet" href="/static/app.css"></head><body class="login">
<main><h1>DexStudio</h1><p>{message}</p>
<form method="get" action="/login"><input type="hidden" name="next" value="{next}">
<label>API token <input name="token" type="password" autocomplete="off" size="50"></label>
<button type="submit">Log in</button></form>
<p class="hint">Start the server with <code>make run</code> for a login link, or create a token
with <code>dexstudio tokens create --role researcher --name you</code>.</p></main></body></html>"""


def _safe_next(target: str | None) -> str:
    # Only same-site relative paths: no open redirect to another host.
    if not target or not target.startswith("/") or target.startswith("//") or "\\" in target:
        return "/"
    return target


@router.get("/login", response_class=HTMLResponse, include_in_schema=False)
def login(request: Request, store: StoreDep, token: str | None = None,
          next: str | None = Query(None)) -> Response:
    target = _safe_next(next)
    if token is None:
        return HTMLResponse(_LOGIN_FORM.format(message="Log in with an API token.",
                                               next=html.escape(target)))
    record = store.tokens.authenticate(token)
    if record is None:
        return HTMLResponse(_LOGIN_FORM.format(message="That token is not valid (or revoked).",
                                               next=html.escape(target)), status_code=401)
    response = RedirectResponse(target, status_code=status.HTTP_303_SEE_OTHER)
    secure = request.url.scheme == "https"
    response.set_cookie(SESSION_COOKIE, token, httponly=True, samesite="strict", secure=secure,
                        max_age=30 * 24 * 3600)
    response.set_cookie(CSRF_COOKIE, secrets.token_urlsafe(24), httponly=False,
                        samesite="strict", secure=secure, max_age=30 * 24 * 3600)
    return response


@router.get("/logout", include_in_schema=False)
def logout() -> Response:
    response = RedirectResponse("/login", status_code=status.HTTP_303_SEE_OTHER)
    response.delete_cookie(SESSION_COOKIE)
    response.delete_cookie(CSRF_COOKIE)
    return response


class WhoAmI(BaseModel):
    name: str
    role: str
    via: str


@router.get("/api/me", response_model=WhoAmI, operation_id="who_am_i", summary="The caller's token")
def who_am_i(principal: Principal = Depends(require("demonstrator"))) -> WhoAmI:
    return WhoAmI(name=principal.name, role=principal.role, via=principal.via)


class TokenCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": [
        {"name": "alice", "role": "researcher"}]})

    name: str = Field(..., min_length=1, max_length=100)
    role: Literal["demonstrator", "researcher", "admin"]


class TokenPublic(BaseModel):
    id: int
    name: str
    role: str
    prefix: str
    created_at: str
    last_used_at: str | None
    revoked_at: str | None
    auto: bool


class TokenCreated(TokenPublic):
    token: str = Field(description="the secret; shown only once")


admin_only = [Depends(require("admin"))]


@router.get("/api/tokens", response_model=list[TokenPublic], operation_id="list_tokens",
            summary="List tokens", dependencies=admin_only)
def list_tokens(store: StoreDep, include_revoked: bool = False) -> list[TokenPublic]:
    return [TokenPublic(**t.to_dict()) for t in store.tokens.list(include_revoked)]


@router.post("/api/tokens", response_model=TokenCreated, status_code=201,
             operation_id="create_token", summary="Create a token", dependencies=admin_only)
def create_token(body: TokenCreate, store: StoreDep) -> TokenCreated:
    token, record = store.tokens.create(body.name, body.role)
    return TokenCreated(**record.to_dict(), token=token)


@router.delete("/api/tokens/{token_id}", response_model=TokenPublic, operation_id="revoke_token",
               summary="Revoke a token", dependencies=admin_only)
def revoke_token(token_id: RowId, store: StoreDep) -> TokenPublic:
    return TokenPublic(**store.tokens.revoke(token_id).to_dict())


def login_redirect(request: Request) -> RedirectResponse:
    """To /login, back to this page afterwards with its query (encoded: a `next` holding its
    own `&` would otherwise lose every parameter after the first, e.g. the studio's `?task=`)."""
    target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
    return RedirectResponse(f"/login?next={quote(target, safe='')}",
                            status_code=status.HTTP_303_SEE_OTHER)


def page_principal(request: Request, role: str) -> Principal | None:
    """For HTML pages: the principal if allowed, else None (the page redirects to /login)."""
    from backend.store.tokens import role_rank

    principal = resolve(request.app, request.headers, request.cookies)
    if principal is None or role_rank(principal.role) < role_rank(role):
        return None
    return principal
