"""The studio page and the files it loads from us alone: `GET /studio` (frontend/studio/),
`GET /viser/` (the installed viser package's own client build: client and server versions
must match) and `GET /static/mediapipe/{file}` (MediaPipe Hands from npm `@mediapipe/hands`).
"""

from __future__ import annotations

from pathlib import Path

from fastapi import HTTPException, Request, status
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response

from backend.api.routes.studio import Demonstrator
from backend.api.strict import strict_router
from backend.core.config import frontend_dir

router = strict_router(tags=["studio"])

FRONTEND = frontend_dir() / "studio"
MEDIAPIPE = frontend_dir() / "node_modules" / "@mediapipe" / "hands"
STUDIO_ASSETS = {"studio.js": "application/javascript", "studio.css": "text/css"}

#: The studio page runs scripts from this server only; MediaPipe needs WebAssembly
#: compilation ('wasm-unsafe-eval', not 'unsafe-eval'), the camera preview a media stream.
STUDIO_CSP = ("default-src 'self'; script-src 'self' 'wasm-unsafe-eval'; "
              "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; connect-src 'self'; "
              "media-src 'self' blob: mediastream:; frame-src 'self'; worker-src 'self' blob:; "
              "object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'")
STUDIO_HEADERS = {"Content-Security-Policy": STUDIO_CSP, "X-Content-Type-Options": "nosniff",
                  "Referrer-Policy": "same-origin", "Cache-Control": "no-store"}
# viser's client is one page of inline scripts: it may only be framed by our own pages.
VISER_HEADERS = {"Content-Security-Policy": "frame-ancestors 'self'",
                 "X-Frame-Options": "SAMEORIGIN", "Cache-Control": "no-cache"}

@router.get("/studio", response_class=HTMLResponse, include_in_schema=False)
def studio_page(request: Request) -> Response:
    from backend.api.routes.access import login_redirect, page_principal

    if page_principal(request, "demonstrator") is None:
        return login_redirect(request)
    return FileResponse(FRONTEND / "index.html", media_type="text/html", headers=STUDIO_HEADERS)


@router.get("/studio/{asset}", include_in_schema=False)
def studio_asset(asset: str) -> Response:
    # An allow-list, not a path: nothing outside these files can be named.
    if asset not in STUDIO_ASSETS:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no studio asset {asset!r}")
    return FileResponse(FRONTEND / asset, media_type=STUDIO_ASSETS[asset],
                        headers={"Cache-Control": "no-cache"})


def _viser_build() -> Path:
    import viser

    return Path(viser.__file__).resolve().parent / "client" / "build"


@router.get("/viser", include_in_schema=False)
def viser_root() -> Response:
    return RedirectResponse("/viser/", status_code=status.HTTP_308_PERMANENT_REDIRECT)


@router.get("/viser/", include_in_schema=False)
def viser_client(_: Demonstrator) -> Response:
    """The installed viser's single-file client (its version matches the server's)."""
    return FileResponse(_viser_build() / "index.html", media_type="text/html",
                        headers=VISER_HEADERS)


_MEDIAPIPE_TYPES = {".js": "application/javascript", ".wasm": "application/wasm",
                    ".data": "application/octet-stream", ".tflite": "application/octet-stream",
                    ".binarypb": "application/octet-stream"}


def mediapipe_files() -> dict[str, Path]:
    """The files of @mediapipe/hands we serve (an allow-list built from the package)."""
    if not MEDIAPIPE.is_dir():
        return {}
    return {p.name: p for p in MEDIAPIPE.iterdir()
            if p.is_file() and p.suffix in _MEDIAPIPE_TYPES}


@router.get("/static/mediapipe/{filename}", include_in_schema=False)
def mediapipe_asset(filename: str) -> Response:
    files = mediapipe_files()
    if not files:
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            "MediaPipe Hands is not installed: run `npm ci` in frontend/ "
                            "(make run does it)")
    path = files.get(filename)
    if path is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no MediaPipe file {filename!r}")
    # The files are versioned by the npm package; let the browser keep them for a day.
    return FileResponse(path, media_type=_MEDIAPIPE_TYPES[path.suffix],
                        headers={"Cache-Control": "public, max-age=86400"})
