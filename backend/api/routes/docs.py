"""OpenAPI docs served entirely by us: the schema and Swagger UI from the npm package
`swagger-ui-dist` (FastAPI's default page would load Swagger UI from a CDN). Both need a token
(the browser's session cookie works); the Swagger UI assets themselves are public files."""

from __future__ import annotations

from pathlib import Path

from fastapi import Depends, HTTPException, Request, Response
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, JSONResponse

from backend.api.auth import require
from backend.api.routes.access import login_redirect, page_principal
from backend.api.strict import strict_router
from backend.core.config import frontend_dir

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
