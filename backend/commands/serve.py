"""`dexstudio serve`: the API server (dashboard, studio, REST) with local workers."""

from __future__ import annotations

import argparse
import logging

from backend.commands import settings_from

log = logging.getLogger(__name__)


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("serve", parents=[common], help="run the web server and local workers")
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="port (default 8000)")
    p.add_argument("--workers", type=int, default=None,
                   help="local worker processes to start with the server (default 1)")
    p.set_defaults(func=cmd_serve)


def print_login_link(settings) -> None:
    """A fresh admin token in a login URL, as Jupyter does (earlier links are revoked)."""
    from backend.store import Store, StoreError

    store = Store.open(settings.db, busy_timeout_s=settings.busy_timeout_s)
    try:
        store.tokens.revoke_auto()
        token, _ = store.tokens.create("login-link", "admin", auto=True)
    except StoreError as exc:  # e.g. a read-only database: serve it, log in with a token
        log.error("no login link: %s. Log in with an existing token (dexstudio tokens list).",
                  exc)
        return
    finally:
        store.close()
    host = "127.0.0.1" if settings.host in ("0.0.0.0", "::") else settings.host
    print(f"\n    DexStudio is starting. Open this link to log in (admin):\n"
          f"    http://{host}:{settings.port}/login?token={token}\n", flush=True)


#: Seconds the server keeps an idle HTTP connection open. Longer than the idle expiry of the
#: clients' connection pools (httpx, thus `backend.client` and the tests: 5 s), so a client
#: always drops an idle connection before the server does: with uvicorn's default (also 5 s)
#: a request sent on a connection at the moment the server closed it failed with "Server
#: disconnected without sending a response" (seen in the studio browser test under load).
KEEP_ALIVE_S = 30


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from backend.api.app import create_app
    from workers.supervisor import LocalWorkerPool

    settings = settings_from(args, host=args.host, port=args.port, workers=args.workers)
    pool = LocalWorkerPool(settings, settings.workers) if settings.workers > 0 else None
    app = create_app(settings, worker_pool=pool)
    if settings.auth:
        print_login_link(settings)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level="info",
                timeout_keep_alive=KEEP_ALIVE_S)
    return 0
