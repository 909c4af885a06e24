"""Request-body limits enforced before the body is read.

FastAPI reads (and spools) a multipart body before any dependency runs, so without this layer
an anonymous client could make the server take in an upload of any size only to be told 401
or 413 afterwards. This ASGI middleware answers first:

* a `Content-Length` over the limit → 413 at once, nothing read;
* a body without `Content-Length` (chunked) is counted while it streams and stopped with 413
  as soon as it passes the limit;
* the upload routes (`POST /api/demos/import`) → 401 before the body is read when the request
  carries no valid token.

The limit is `Settings.max_upload_mb` plus a little room for multipart framing and the form's
text fields; the import route itself still refuses a *file* over `max_upload_mb` exactly.
Errors are JSON (`{"detail": …}`) like every other error of the API.
"""

from __future__ import annotations

from starlette.datastructures import Headers
from starlette.exceptions import HTTPException
from starlette.requests import HTTPConnection
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

#: Room for multipart boundaries, part headers and the text fields beside the file.
MULTIPART_SLACK_BYTES = 64 * 1024
#: Routes that take uploads: authenticated before their body is read.
UPLOAD_ROUTES = frozenset({("POST", "/api/demos/import")})


def too_large_detail(size: int | None, limit: int) -> str:
    size_text = f"of {size} bytes " if size is not None else ""
    return (f"request body {size_text}exceeds the limit of {limit} bytes "
            f"(DEXSTUDIO_MAX_UPLOAD_MB)")


class BodyLimitMiddleware:
    """413 for request bodies over `max_bytes`, decided from Content-Length when it is sent;
    401 for unauthenticated uploads before their body is read."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        declared = headers.get("content-length")
        if declared is not None:
            try:
                size = int(declared)
            except ValueError:
                await self._reply(scope, receive, send, 400,
                                  f"bad Content-Length header {declared[:40]!r}")
                return
            if size > self.max_bytes:
                await self._reply(scope, receive, send, 413,
                                  too_large_detail(size, self.max_bytes))
                return
        if (scope["method"], scope["path"]) in UPLOAD_ROUTES and not await self._authenticated(scope):
            await self._reply(scope, receive, send, 401, "a valid API token is required",
                              {"WWW-Authenticate": "Bearer"})
            return
        received = 0
        limit = self.max_bytes

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    # FastAPI re-raises HTTPExceptions from the body reader as they are, so
                    # this becomes the usual JSON error response.
                    raise HTTPException(413, too_large_detail(None, limit))
            return message

        await self.app(scope, limited_receive, send)

    async def _authenticated(self, scope: Scope) -> bool:
        from backend.api.auth import resolve_async

        connection = HTTPConnection(scope)
        app = scope.get("app")
        if app is None:
            return True  # not mounted in our app (tests of the middleware alone)
        principal = await resolve_async(app, connection.headers, connection.cookies)
        return principal is not None

    @staticmethod
    async def _reply(scope: Scope, receive: Receive, send: Send, status: int, detail: str,
                     headers: dict[str, str] | None = None) -> None:
        # The unread body stays unread: the server closes the connection after the reply.
        response = JSONResponse({"detail": detail}, status_code=status,
                                headers={"Connection": "close", **(headers or {})})
        await response(scope, receive, send)
