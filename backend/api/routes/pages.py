"""The experiment dashboard's HTML pages and its static assets.

Pages (`/`, `/demos`, `/demos/{id}`, `/runs`, `/runs/{id}`, `/compare`, `/experiments`,
`/experiments/{id}`) are static HTML shells
from `frontend/dashboard/`; their scripts in `frontend/static/` fetch everything from the REST
API with the session cookie. A page needs a researcher session: without one the browser is
sent to `/login?next=…`; a lower role gets a 403 page. `/static/vendor/plotly.min.js` is the
copy bundled in the installed `plotly` Python package (never a CDN).

Static assets are public (the login page needs the stylesheet); they hold no data. Pages
carry a Content-Security-Policy that allows scripts from this server only. None of these
routes appear in the OpenAPI schema. Must not import the store or the learning code.
"""

from __future__ import annotations

import functools
import html
import re
from pathlib import Path

from fastapi import HTTPException, Request, Response, status
from fastapi.responses import FileResponse, HTMLResponse

from backend.api.auth import resolve
from backend.api.routes.access import login_redirect
from backend.api.strict import strict_router
from backend.core.config import frontend_dir
from backend.store.tokens import role_rank

DASHBOARD = frontend_dir() / "dashboard"
STATIC = frontend_dir() / "static"
PAGE_ROLE = "researcher"

#: Scripts and styles from this server only; plotly sets inline styles and renders
#: downloads/images through data:/blob: URLs; videos play from blob: URLs of responses the
#: page fetched from this server (Dex.loadVideo, so it can show why a video is missing).
CONTENT_SECURITY_POLICY = ("default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
                           "img-src 'self' data: blob:; media-src 'self' blob:; "
                           "connect-src 'self'; object-src 'none'; "
                           "base-uri 'none'; form-action 'self'; frame-ancestors 'none'")
PAGE_HEADERS = {"Content-Security-Policy": CONTENT_SECURITY_POLICY,
                "X-Content-Type-Options": "nosniff", "Referrer-Policy": "same-origin",
                "Cache-Control": "no-store"}

_FORBIDDEN = """<!doctype html><html><head><meta charset="utf-8"><title>DexStudio</title>
<link rel="stylesheet" href="/static/app.css"></head><body class="login"><main>
<h1>DexStudio</h1><p>The dashboard needs the researcher role; this session's token is
{role}.</p><p><a href="/studio">Open the studio</a> · <a href="/logout">Log in with another
token</a></p></main></body></html>"""

router = strict_router(include_in_schema=False)


def plotly_js_path() -> Path:
    """The plotly.min.js bundled with the installed plotly Python package."""
    import plotly

    path = Path(plotly.__file__).resolve().parent / "package_data" / "plotly.min.js"
    if not path.is_file():
        raise FileNotFoundError(f"plotly.min.js not found at {path}; reinstall the plotly package")
    return path


_FRONT_MATTER = re.compile(r"^<!-- title: (?P<title>[^|]+) \| script: (?P<script>\w+) \| "
                          r"page: (?P<page>\w+) \| nav: (?P<nav>\w+) -->\n")


@functools.cache
def _page_html(name: str) -> str:
    """A page = the shared shell `_layout.html` (head, nav) around the page's own main
    content; the page file's first line names its title, script and nav entry."""
    text = (DASHBOARD / f"{name}.html").read_text(encoding="utf-8")
    match = _FRONT_MATTER.match(text)
    if match is None:
        raise ValueError(f"{name}.html does not start with its front-matter comment")
    layout = (DASHBOARD / "_layout.html").read_text(encoding="utf-8")
    return layout.format(content=text[match.end():].rstrip("\n"),
                         **{k: html.escape(v.strip()) for k, v in match.groupdict().items()})


def _page(request: Request, name: str) -> Response:
    principal = resolve(request.app, request.headers, request.cookies)
    if principal is None:
        return login_redirect(request)
    if role_rank(principal.role) < role_rank(PAGE_ROLE):
        return HTMLResponse(_FORBIDDEN.format(role=principal.role), status_code=403,
                            headers=PAGE_HEADERS)
    return HTMLResponse(_page_html(name), headers=PAGE_HEADERS)


@router.get("/", response_class=HTMLResponse)
def overview_page(request: Request) -> Response:
    """Demo counts per task and source, demo success, active and recent runs."""
    return _page(request, "overview")


@router.get("/demos", response_class=HTMLResponse)
def demos_page(request: Request) -> Response:
    """The demos table: filters, sorting, selection → download / tag / delete; upload."""
    return _page(request, "demos")


@router.get("/demos/{demo_id}", response_class=HTMLResponse)
def demo_page(request: Request, demo_id: int) -> Response:
    """One demo: metadata, trajectory plots, downloads, replay in the studio."""
    return _page(request, "demo")


@router.get("/runs", response_class=HTMLResponse)
def runs_page(request: Request) -> Response:
    """The runs table and the launch form."""
    return _page(request, "runs")


@router.get("/runs/{run_id}", response_class=HTMLResponse)
def run_page(request: Request, run_id: int) -> Response:
    """One run: live curves, reward maps, config, logs, policy downloads."""
    return _page(request, "run")


@router.get("/compare", response_class=HTMLResponse)
def compare_page(request: Request) -> Response:
    """Several runs or groups overlaid (seeds as mean ± std), with config differences."""
    return _page(request, "compare")


@router.get("/experiments", response_class=HTMLResponse)
def experiments_page(request: Request) -> Response:
    """The experiments list and the launch form (a file, pasted JSON or a shipped one)."""
    return _page(request, "experiments")


@router.get("/experiments/{experiment_id}", response_class=HTMLResponse)
def experiment_page(request: Request, experiment_id: int) -> Response:
    """One experiment's report: curves with bands per variant, the table, reward maps."""
    return _page(request, "experiment")


@router.get("/static/vendor/plotly.min.js")
def plotly_js() -> Response:
    """plotly.js from the installed plotly package."""
    try:
        path = plotly_js_path()
    except FileNotFoundError as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from exc
    return FileResponse(path, media_type="text/javascript",
                        headers={"Cache-Control": "public, max-age=86400",
                                 "X-Content-Type-Options": "nosniff"})


@router.get("/favicon.ico")
def favicon() -> Response:
    """The dashboard's icon (SVG), for browsers that ask for /favicon.ico."""
    return FileResponse(STATIC / "favicon.svg", media_type="image/svg+xml",
                        headers={"Cache-Control": "public, max-age=86400"})


_MEDIA_TYPES = {".css": "text/css", ".js": "text/javascript", ".svg": "image/svg+xml",
                ".png": "image/png", ".ico": "image/x-icon"}
_ASSET_NAME = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9_.-]*$")


@router.get("/static/{filename}")
def static_asset(filename: str) -> Response:
    """The dashboard's own css/js (one path segment: `/static/<sub>/…` belongs to others,
    e.g. the studio's MediaPipe files)."""
    path = STATIC / filename
    if not _ASSET_NAME.match(filename) or path.suffix not in _MEDIA_TYPES or not path.is_file():
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no static file {filename!r}")
    return FileResponse(path, media_type=_MEDIA_TYPES[path.suffix],
                        headers={"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"})
