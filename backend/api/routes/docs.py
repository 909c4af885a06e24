"""OpenAPI docs served entirely by us: the schema and Swagger UI from the npm package
`swagger-ui-dist` (FastAPI's default page would load Swagger UI from a CDN). Both need a token
(the browser's session cookie works); the Swagger UI assets themselves are public files.
The docs site (guides, CLI and REST reference, results; built by `make docs` with mkdocs) is
served at /guide, offline: nothing in it loads from elsewhere."""

from __future__ import annotations

from pathlib import Path

from fastapi import Depends, HTTPException, Request, Response
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse

from backend.api.auth import require
from backend.api.routes.access import login_redirect, page_principal
from backend.api.strict import strict_router
from backend.core.config import docs_site_dir, frontend_dir

router = strict_router(include_in_schema=False)
SWAGGER_DIR = frontend_dir() / "node_modules" / "swagger-ui-dist"
SWAGGER_FILES = {"swagger-ui-bundle.js": "text/javascript", "swagger-ui.css": "text/css",
                 "favicon-32x32.png": "image/png"}


@router.get("/openapi.json", dependencies=[Depends(require("demonstrator"))])
def openapi_schema(request: Request) -> JSONResponse:
    return JSONResponse(request.app.openapi())


@router.get("/docs")
def swagger_ui(request: Request) -> Response:
    if page_principal(request, "demonstrator") is None:
        return login_redirect(request)
    return get_swagger_ui_html(openapi_url="/openapi.json", title="DexStudio API",
                               swagger_js_url="/static/swagger/swagger-ui-bundle.js",
                               swagger_css_url="/static/swagger/swagger-ui.css",
                               swagger_favicon_url="/static/swagger/favicon-32x32.png")


@router.get("/static/swagger/{filename}")
def swagger_asset(filename: str) -> FileResponse:
    media = SWAGGER_FILES.get(filename)  # allow-list: no path from the request reaches the disk
    path: Path = SWAGGER_DIR / filename
    if media is None or not path.is_file():
        raise HTTPException(404, f"no such file {filename!r}")
    return FileResponse(path, media_type=media, headers={"Cache-Control": "max-age=86400"})


GUIDE_TYPES = {".html": "text/html; charset=utf-8", ".css": "text/css", ".js": "text/javascript",
               ".json": "application/json", ".svg": "image/svg+xml", ".png": "image/png",
               ".ico": "image/x-icon", ".woff2": "font/woff2", ".xml": "application/xml",
               ".txt": "text/plain; charset=utf-8", ".map": "application/json"}
# The theme sets its colour scheme with small inline scripts; everything else is a file of ours.
GUIDE_CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' "
             "'unsafe-inline'; img-src 'self' data:; frame-ancestors 'self'")


@router.get("/guide")
def guide_index() -> RedirectResponse:
    return RedirectResponse("/guide/index.html", status_code=307)


@router.get("/guide/{path:path}")
def guide_file(path: str, request: Request) -> Response:
    """A file of the built docs site; the whole site needs a token, as /docs does."""
    if page_principal(request, "demonstrator") is None:
        return login_redirect(request)
    root = docs_site_dir()
    if not (root / "index.html").is_file():
        return HTMLResponse("<h1>The guide is not built</h1><p>Run <code>make docs</code> (or "
                            "<code>make run</code>, which builds it) in the repository.</p>",
                            status_code=404)
    parts = (path or "index.html").split("/")
    # Plain names only (no "..", ".", empty, NUL or backslash parts), resolved inside the site
    # and of a known type: no path from the request reaches anything but the site's files.
    if any(p in ("", ".", "..") or "\x00" in p or "\\" in p for p in parts):
        raise HTTPException(404, f"no such page {path[:200]!r} in the guide")
    target = root.joinpath(*parts).resolve()
    media = GUIDE_TYPES.get(target.suffix)
    if not target.is_relative_to(root.resolve()) or media is None or not target.is_file():
        raise HTTPException(404, f"no such page {path[:200]!r} in the guide")
    return FileResponse(target, media_type=media, headers={
        "Content-Security-Policy": GUIDE_CSP, "X-Content-Type-Options": "nosniff",
        "Cache-Control": "no-cache"})
