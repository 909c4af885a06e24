"""Who may do what: a table of every route of the app (HTTP, pages and WebSockets) × every role.

`ROUTES` names, for each (method, path) of `app.routes`, who may use it; a route missing from
the table fails `test_every_route_is_in_the_table`, so a new route cannot ship without a
decision. The expectations:

* public — anyone (health, login/logout, static assets that hold no data);
* api:R — no token → 401 JSON, a role below R → 403 JSON, R and above → the handler runs
  (not 401/403, never 5xx; most rows also pin the exact status);
* page:R — no token → 303 to /login?next=…, a role below R → 403 page, R and above → 200;
* ws:R — no token → the handshake is closed with 1008; R and above → accepted.

Role rules: demonstrator = studio + record/upload demos + read demo metadata; researcher =
also runs, policies, downloads, demo edit/delete; admin = also tokens. Also here: revoked
tokens, cookie sessions (CSRF header and Origin on every changing route), and cross-origin
WebSocket handshakes. Everything runs in-process (TestClient) on one temporary database.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Any

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from backend.api.app import create_app
from backend.core.config import Settings
from tests.helpers.server import dexstudio

ROLES = ("demonstrator", "researcher", "admin")
RANK = {None: -1, "demonstrator": 0, "researcher": 1, "admin": 2}
MISSING = 987654  # an id that exists nowhere: destructive routes are tried on it


@dataclass(frozen=True)
class Rule:
    kind: str  # public | api | page | ws
    role: str | None = None  # the lowest role allowed (None: public)
    ok: int | None = None  # the exact status an allowed caller gets (None: any non-4xx/5xx auth)


def public(ok: int | None = 200) -> Rule:
    return Rule("public", None, ok)


def api(role: str, ok: int | None = 200) -> Rule:
    return Rule("api", role, ok)


def page(role: str) -> Rule:
    return Rule("page", role, 200)


def ws(role: str) -> Rule:
    return Rule("ws", role)


S = "/api/studio/sessions/{session_id}"
ROUTES: dict[tuple[str, str], Rule] = {
    ("GET", "/api/health"): public(),
    ("GET", "/openapi.json"): api("demonstrator"),
    ("GET", "/docs"): page("demonstrator"),
    ("GET", "/guide"): public(307),  # to /guide/index.html, which needs a token
    ("GET", "/guide/{path:path}"): page("demonstrator"),
    ("GET", "/static/swagger/{filename}"): public(),
    ("GET", "/login"): public(),
    ("GET", "/logout"): public(303),
    ("GET", "/api/me"): api("demonstrator"),
    ("GET", "/api/tokens"): api("admin"),
    ("POST", "/api/tokens"): api("admin", 201),
    ("DELETE", "/api/tokens/{token_id}"): api("admin", 404),
    ("GET", "/api/demos"): api("demonstrator"),
    ("GET", "/api/demos/summary"): api("demonstrator"),
    ("GET", "/api/demos/export"): api("researcher"),
    ("POST", "/api/demos/import"): api("demonstrator", 201),
    ("GET", "/api/demos/{demo_id}"): api("demonstrator"),
    ("GET", "/api/demos/{demo_id}/download"): api("researcher"),
    ("GET", "/api/demos/{demo_id}/series"): api("demonstrator"),
    ("GET", "/api/demos/{demo_id}/video"): api("demonstrator"),  # a view, like the series
    ("PATCH", "/api/demos/{demo_id}"): api("researcher"),
    ("POST", "/api/demos/{demo_id}/trim"): api("researcher", 422),  # a DAPG demo: no head cut
    ("GET", "/api/demos/{demo_id}/history"): api("demonstrator"),
    ("DELETE", "/api/demos/{demo_id}"): api("researcher", 404),
    ("POST", "/api/datasets"): api("researcher", 201),
    ("GET", "/api/datasets"): api("researcher"),
    ("GET", "/api/datasets/{name}"): api("researcher", 404),  # none of that name
    ("GET", "/api/datasets/{name}/{version}"): api("researcher", 404),
    ("GET", "/api/datasets/{name}/{version}/download"): api("researcher", 404),
    ("GET", "/api/algorithms"): api("researcher"),
    ("POST", "/api/runs"): api("researcher", 201),
    ("GET", "/api/runs"): api("researcher"),
    ("GET", "/api/runs/{run_id}"): api("researcher"),
    ("PATCH", "/api/runs/{run_id}"): api("researcher"),
    ("POST", "/api/runs/record"): api("researcher", 201),
    # A run key that does not hold the (finished) run: 409, before any body is parsed.
    ("POST", "/api/runs/{run_id}/record/metrics"): api("researcher", 409),
    ("PUT", "/api/runs/{run_id}/record/policy"): api("researcher", 409),
    ("POST", "/api/runs/{run_id}/record/end"): api("researcher", 409),
    ("POST", "/api/runs/{run_id}/cancel"): api("researcher", 409),  # the run has finished
    ("DELETE", "/api/runs/{run_id}"): api("researcher", 404),
    ("GET", "/api/runs/{run_id}/metrics"): api("researcher"),
    ("GET", "/api/runs/{run_id}/events"): api("researcher"),
    ("GET", "/api/runs/{run_id}/logs"): api("researcher"),
    ("GET", "/api/runs/{run_id}/policy"): api("researcher"),
    ("GET", "/api/runs/{run_id}/reward-map"): api("researcher", 404),  # BC has no reward map
    ("GET", "/api/runs/{run_id}/reward-demos"): api("researcher", 404),  # nor a reward along demos
    ("POST", "/api/runs/{run_id}/fixed-reward"): api("researcher", 422),  # BC learns no reward
    ("GET", "/api/runs/{run_id}/fixed-reward"): api("researcher"),  # BC: no checkpoints to offer
    ("POST", "/api/experiments"): api("researcher", 201),
    ("GET", "/api/experiments"): api("researcher"),
    ("GET", "/api/experiments/files"): api("researcher"),
    ("GET", "/api/experiments/{experiment_id}"): api("researcher", 404),  # none exists
    ("GET", "/api/experiments/{experiment_id}/report"): api("researcher", 404),
    ("GET", "/api/runs/{run_id}/video/info"): api("researcher"),
    ("GET", "/api/runs/{run_id}/video"): api("researcher"),  # the finished run's worker rendered it
    ("GET", "/api/policies"): api("researcher"),
    ("GET", "/api/policies/{run_id}/download"): api("researcher"),
    ("GET", "/api/workers"): api("researcher"),
    ("GET", "/api/settings"): api("demonstrator"),  # what the runs and studio forms are built from
    ("GET", "/"): page("researcher"),
    ("GET", "/demos"): page("researcher"),
    ("GET", "/demos/{demo_id}"): page("researcher"),
    ("GET", "/runs"): page("researcher"),
    ("GET", "/runs/{run_id}"): page("researcher"),
    ("GET", "/compare"): page("researcher"),
    ("GET", "/experiments"): page("researcher"),
    ("GET", "/experiments/{experiment_id}"): page("researcher"),
    ("GET", "/static/vendor/plotly.min.js"): public(),
    ("GET", "/favicon.ico"): public(),
    ("GET", "/static/{filename}"): public(),
    ("GET", "/studio"): page("demonstrator"),
    ("GET", "/studio/{asset}"): public(),
    ("GET", "/viser"): public(308),
    ("GET", "/viser/"): api("demonstrator"),
    ("GET", "/static/mediapipe/{filename}"): public(),
    ("POST", "/api/studio/sessions"): api("demonstrator", 201),
    ("GET", "/api/studio/sessions"): api("demonstrator"),
    ("GET", S): api("demonstrator"),
    ("PATCH", S): api("demonstrator"),
    ("DELETE", S): api("demonstrator", 404),  # tried on a session that does not exist
    ("POST", S + "/reset"): api("demonstrator"),
    ("POST", S + "/recording/start"): api("demonstrator"),
    ("POST", S + "/recording/stop"): api("demonstrator"),
    ("POST", S + "/recording/save"): api("demonstrator", None),  # 200, or 409 if 0 steps
    ("POST", S + "/recording/discard"): api("demonstrator"),
    ("POST", S + "/teleop"): api("demonstrator"),
    ("POST", S + "/playback"): api("demonstrator"),
    ("POST", S + "/playback/seek"): api("demonstrator"),
    ("POST", S + "/playback/play"): api("demonstrator"),
    ("POST", S + "/watch"): api("researcher"),
    ("POST", S + "/live"): api("demonstrator"),
    ("POST", S + "/reward-field"): api("researcher"),
    ("POST", S + "/calibrate"): api("demonstrator", 409),  # no tracked frames in this session
    ("WS", "/viser/ws/{session_id}"): ws("demonstrator"),
    ("WS", "/ws/studio/{session_id}"): ws("demonstrator"),
}


def app_routes(app: Any) -> set[tuple[str, str]]:
    """Every (method, path) the app serves; WebSockets as ("WS", path). Walks included
    routers (FastAPI ≥ 0.16x keeps them as nested route groups)."""
    found: set[tuple[str, str]] = set()

    def walk(routes: list[Any], prefix: str) -> None:
        for route in routes:
            if hasattr(route, "original_router"):
                walk(route.original_router.routes, prefix + (route.include_context.prefix or ""))
            elif hasattr(route, "routes") and not hasattr(route, "path"):
                walk(route.routes, prefix)
            elif type(route).__name__.endswith("WebSocketRoute"):
                found.add(("WS", prefix + route.path))
            else:
                for method in route.methods - {"HEAD"}:
                    found.add((method, prefix + route.path))

    walk(app.routes, "")
    return found


# ====================================================================== fixture
@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """A database with the door demos, one finished BC run, a token per role (and a revoked
    one), a studio session per role, and the app on it."""
    from tests.helpers.data import door_database, role_tokens
    from tests.helpers.runs import finished_bc_run

    db = tmp_path_factory.mktemp("roles") / "roles.sqlite"
    # A docs site of one page stands for the built one (tests/test_docs.py builds the real one).
    site = tmp_path_factory.mktemp("site")
    (site / "index.html").write_text("<h1>guide</h1>")
    os.environ["DEXSTUDIO_DOCS_SITE"] = str(site)
    # Sessions live until the module ends: no test may lose one to the idle reaper on a slow day.
    settings = Settings(db=db, auth=True, workers=0, studio_idle_timeout_s=86_400)
    store = door_database(db, demonstrator="dapg-human")
    tokens = role_tokens(store, ROLES)
    revoked, record = store.tokens.create("t-revoked", "admin")
    store.tokens.revoke(record.id)
    run_id = finished_bc_run(store, settings, demos="ids:1,2", epochs=1)
    with TestClient(create_app(settings)) as client:
        upload = client.get("/api/demos/export", params={"task": "door", "ids": "3", "format": "json"},
                            headers=bearer(tokens["researcher"])).content
        sessions = {}
        for role in ROLES:
            created = client.post("/api/studio/sessions", json={"input_source": "teleop"},
                                  headers=bearer(tokens[role]))
            assert created.status_code == 201, created.text
            sessions[role] = created.json()["id"]
        yield {"client": client, "store": store, "tokens": tokens, "revoked": revoked,
               "run_id": run_id, "upload": upload, "sessions": sessions, "db": db}
    store.close()


def bearer(token: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"} if token else {}


def request_for(method: str, path: str, env: dict, role: str | None) -> tuple[str, dict]:
    """A concrete, valid request for the route (ids that exist, except on destructive routes)."""
    session = env["sessions"].get(role or "demonstrator")
    run_id = env["run_id"]
    values = {"demo_id": 2, "run_id": run_id, "session_id": session, "token_id": MISSING,
              "filename": "app.css", "asset": "studio.js", "experiment_id": MISSING,
              "name": "no-such-dataset", "version": 1, "path": "index.html"}
    if (method, path) in (("DELETE", "/api/demos/{demo_id}"), ("DELETE", "/api/runs/{run_id}")):
        values.update(demo_id=MISSING, run_id=MISSING)
    if (method, path) == ("DELETE", S):
        values["session_id"] = "no-such-session"
    if path == "/static/swagger/{filename}":
        values["filename"] = "swagger-ui.css"
    if path == "/static/mediapipe/{filename}":
        values["filename"] = "hands.js"
    url = path.replace("{path:path}", "{path}").format(**values)
    bodies: dict[tuple[str, str], dict] = {
        ("POST", "/api/tokens"): {"json": {"name": "made-by-test", "role": "demonstrator"}},
        ("POST", "/api/demos/import"): {
            "files": {"file": ("one.json", env["upload"], "application/json")},
            "data": {"task": "door", "tags": f"from-{role}"}},
        ("GET", "/api/demos/export"): {"params": {"task": "door", "ids": "1,2", "format": "npz"}},
        ("PATCH", "/api/demos/{demo_id}"): {"json": {"notes": f"seen by {role}"}},
        ("POST", "/api/demos/{demo_id}/trim"): {"json": {"start": 5, "stop": 50}},
        ("POST", "/api/datasets"): {"json": {"name": f"by-{role}", "task": "door",
                                             "demos": "ids:1"}},
        ("POST", "/api/runs"): {"json": {"preset": "BC", "task": "door", "demos": "ids:1",
                                         "config": {"epochs": 1}, "seeds": [RANK[role] + 10]}},
        ("PATCH", "/api/runs/{run_id}"): {"json": {"notes": f"seen by {role}"}},
        ("POST", "/api/runs/{run_id}/fixed-reward"): {"json": {"iterations": 1}},
        ("POST", "/api/experiments"): {"json": {
            "name": f"by {role}", "tasks": ["door"], "demos": "ids:1", "seeds": [RANK[role] + 20],
            "iterations": 1, "variants": [{"name": "bc", "preset": "BC"}]}},
        ("POST", "/api/runs/record"): {"json": {"task": "door", "algo": "script", "iterations": 1}},
        ("POST", "/api/runs/{run_id}/record/metrics"): {
            "json": {"metrics": [{"iteration": 10**6}]}, "headers": {"X-Run-Key": "k" * 32}},
        ("PUT", "/api/runs/{run_id}/record/policy"): {
            "content": b"not a policy", "headers": {"X-Run-Key": "k" * 32}},
        ("POST", "/api/runs/{run_id}/record/end"): {
            "json": {"status": "succeeded"}, "headers": {"X-Run-Key": "k" * 32}},
        ("POST", "/api/studio/sessions"): {"json": {"input_source": "teleop"}},
        ("PATCH", S): {"json": {"demonstrator": f"{role}-person"}},
        ("POST", S + "/reset"): {"json": {"seed": 5}},
        ("POST", S + "/recording/save"): {"json": {"tags": ["roles-test"]}},
        ("POST", S + "/teleop"): {"json": {"grasp": 0.5}},
        ("POST", S + "/playback"): {"json": {"demo_id": 1}},
        ("POST", S + "/playback/seek"): {"json": {"step": 3}},
        ("POST", S + "/playback/play"): {"json": {"playing": False}},
        ("POST", S + "/watch"): {"json": {"run_id": run_id}},
        ("POST", S + "/reward-field"): {"json": {"run_id": None}},
        ("POST", S + "/calibrate"): {"json": {"seconds": 1.0}},
    }
    kwargs = dict(bodies.get((method, path), {}))
    if (method, path) == ("GET", "/api/runs/{run_id}/events"):
        kwargs["params"] = {"after": 10**6}  # the run has ended: the stream ends at once
    return url, kwargs


def websocket_outcome(client: TestClient, url: str, headers: dict[str, str]) -> tuple[str, Any]:
    """("accepted", first message) or ("closed", close code) for a WebSocket handshake."""
    try:
        with client.websocket_connect(url, headers=headers) as socket:
            message = socket.receive()
            if message["type"] == "websocket.close":
                return "closed", message.get("code")
            return "accepted", message.get("text")
    except WebSocketDisconnect as exc:
        return "closed", exc.code


# ====================================================================== tests
def test_every_route_is_in_the_table(env):
    served = app_routes(env["client"].app)
    assert served - set(ROUTES) == set(), "routes without a row in ROUTES (decide who may use them)"
    assert set(ROUTES) - served == set(), "rows in ROUTES for routes the app no longer has"


@pytest.mark.parametrize("role", [None, *ROLES], ids=["anonymous", *ROLES])
def test_each_role_gets_exactly_its_routes(env, role):
    client: TestClient = env["client"]
    token = env["tokens"].get(role) if role else None
    failures = []
    for (method, path), rule in ROUTES.items():
        url, kwargs = request_for(method, path, env, role)
        allowed = rule.kind == "public" or RANK[role] >= RANK[rule.role]
        if rule.kind == "ws":
            outcome, detail = websocket_outcome(client, url, bearer(token))
            if path.startswith("/viser/ws") and allowed:
                # An allowed viewer for a session it cannot see is accepted, then closed 4404;
                # on its own session the relay would connect upstream (tested live elsewhere).
                outcome, detail = websocket_outcome(client, url.replace(
                    env["sessions"][role], "no-such-session"), bearer(token))
                ok = outcome == "closed" and detail == 4404
            elif allowed:
                ok = outcome == "accepted" and json.loads(detail)["type"] == "welcome"
            else:
                ok = outcome == "closed" and detail == 1008
            if not ok:
                failures.append(f"WS {url}: {outcome} {detail}")
            continue
        extra_headers = kwargs.pop("headers", {})
        response = client.request(method, url, headers={**bearer(token), **extra_headers},
                                  follow_redirects=False, **kwargs)
        status = response.status_code
        if status >= 500:
            failures.append(f"{method} {url}: {status} {response.text[:200]}")
        elif rule.kind == "page" and not allowed and role is None:
            location = response.headers.get("location", "")
            if status != 303 or not location.startswith("/login?next="):
                failures.append(f"{method} {url}: anonymous got {status} → {location!r}")
        elif not allowed:
            expected = 401 if role is None else 403
            if status != expected:
                failures.append(f"{method} {url}: {role} got {status}, expected {expected}")
            elif rule.kind == "api":
                detail = response.json()["detail"]
                if role is not None and rule.role not in detail:
                    failures.append(f"{method} {url}: 403 without naming the role: {detail}")
        elif status in (401, 403):
            failures.append(f"{method} {url}: {role or 'anonymous'} refused ({status}) "
                            f"{response.text[:200]}")
        elif rule.ok is not None and status != rule.ok:
            failures.append(f"{method} {url}: {role or 'anonymous'} got {status}, expected "
                            f"{rule.ok}: {response.text[:200]}")
    assert not failures, "\n".join(failures)


def test_refusals_are_json_with_a_reason(env):
    client = env["client"]
    anonymous = client.get("/api/runs")
    assert anonymous.status_code == 401 and anonymous.headers["www-authenticate"] == "Bearer"
    assert anonymous.json() == {"detail": "a valid API token is required"}
    low = client.delete("/api/tokens/1", headers=bearer(env["tokens"]["researcher"]))
    assert low.status_code == 403
    assert "admin role" in low.json()["detail"] and "researcher" in low.json()["detail"]
    forbidden_page = client.get("/runs", headers=bearer(env["tokens"]["demonstrator"]))
    assert forbidden_page.status_code == 403 and "researcher role" in forbidden_page.text


def test_revoked_tokens_are_refused_everywhere(env):
    client, revoked = env["client"], env["revoked"]
    assert client.get("/api/me", headers=bearer(revoked)).status_code == 401
    assert client.get("/api/tokens", headers=bearer(revoked)).status_code == 401
    page_response = client.get("/demos", headers=bearer(revoked), follow_redirects=False)
    assert page_response.status_code == 303 and page_response.headers["location"].startswith("/login")
    assert client.get("/login", params={"token": revoked}).status_code == 401
    sid = env["sessions"]["admin"]
    assert websocket_outcome(client, f"/ws/studio/{sid}", bearer(revoked)) == ("closed", 1008)
    assert websocket_outcome(client, f"/ws/studio/{sid}?token={revoked}", {}) == ("closed", 1008)
    assert client.get("/api/health", headers=bearer(revoked)).status_code == 200  # still public


@pytest.mark.server
def test_a_token_revoked_with_the_cli_stops_working_at_once(env):
    client, store = env["client"], env["store"]
    token, record = store.tokens.create("short-lived", "researcher")
    assert client.get("/api/runs", headers=bearer(token)).status_code == 200
    client.get("/login", params={"token": token})  # a browser session with the same token
    try:
        assert client.get("/api/runs").status_code == 200
        dexstudio("tokens", "revoke", str(record.id), db=env["db"])
        assert client.get("/api/runs", headers={"Authorization": f"Bearer {token}"}).status_code == 401
        client.headers.pop("Authorization", None)
        assert client.get("/api/runs").status_code == 401  # the cookie session ends too
        assert client.get("/runs", follow_redirects=False).status_code == 303
    finally:
        client.cookies.clear()


def _changing_routes() -> list[tuple[str, str]]:
    return [key for key, rule in ROUTES.items()
            if key[0] in ("POST", "PATCH", "DELETE", "PUT") and rule.kind == "api"]


def test_cookie_changes_need_the_csrf_header_and_our_origin_on_every_route(env):
    client, store = env["client"], env["store"]
    login = client.get("/login", params={"token": env["tokens"]["admin"], "next": "/"},
                       follow_redirects=False)
    assert login.status_code == 303
    cookie_header = login.headers.get_list("set-cookie")
    assert any("dex_session=" in c and "HttpOnly" in c and "SameSite=strict" in c.replace("samesite", "SameSite")
               for c in cookie_header), cookie_header
    csrf = client.cookies.get("dex_csrf")
    demos_before, runs_before = store.demos.count(), len(store.runs.list())
    failures = []
    try:
        for method, path in _changing_routes():
            url, kwargs = request_for(method, path, env, "admin")
            extra = kwargs.pop("headers", {})
            missing = client.request(method, url, headers=extra, **kwargs)
            if missing.status_code != 403 or "x-csrf-token" not in missing.json()["detail"]:
                failures.append(f"{method} {url} without the CSRF header: {missing.status_code}")
            wrong = client.request(method, url, headers={**extra, "X-CSRF-Token": "forged"},
                                   **kwargs)
            if wrong.status_code != 403:
                failures.append(f"{method} {url} with a forged CSRF header: {wrong.status_code}")
            cross = client.request(method, url, headers={**extra, "X-CSRF-Token": csrf,
                                                         "Origin": "http://evil.example"}, **kwargs)
            if cross.status_code != 403 or "cross-site" not in cross.json()["detail"]:
                failures.append(f"{method} {url} from another origin: {cross.status_code}")
        assert (store.demos.count(), len(store.runs.list())) == (demos_before, runs_before)
        # The same change with the header from our own origin goes through.
        accepted = client.patch("/api/demos/2", json={"notes": "by cookie"},
                                headers={"X-CSRF-Token": csrf, "Origin": "http://testserver"})
        assert accepted.status_code == 200 and store.demos.get(2).notes == "by cookie"
        # Reads need neither.
        assert client.get("/api/demos/2").status_code == 200
    finally:
        client.cookies.clear()
    assert not failures, "\n".join(failures)


def test_websockets_refuse_cross_origin_cookie_handshakes(env):
    client = env["client"]
    sid = env["sessions"]["admin"]
    client.get("/login", params={"token": env["tokens"]["admin"]})
    try:
        for url in (f"/ws/studio/{sid}", "/viser/ws/no-such-session"):
            evil = websocket_outcome(client, url, {"Origin": "http://evil.example"})
            assert evil == ("closed", 1008), (url, evil)
        same = websocket_outcome(client, f"/ws/studio/{sid}", {"Origin": "http://testserver"})
        assert same[0] == "accepted" and json.loads(same[1])["type"] == "welcome"
        relay = websocket_outcome(client, "/viser/ws/no-such-session", {"Origin": "http://testserver"})
        assert relay == ("closed", 4404)  # authenticated: only the session is unknown
    finally:
        client.cookies.clear()
    # Without any credentials, both sockets refuse the handshake.
    for url in (f"/ws/studio/{sid}", f"/viser/ws/{sid}"):
        assert websocket_outcome(client, url, {}) == ("closed", 1008)


def test_sessions_are_private_to_their_owner(env):
    client, tokens, sessions = env["client"], env["tokens"], env["sessions"]
    other = client.get(f"/api/studio/sessions/{sessions['researcher']}",
                       headers=bearer(tokens["demonstrator"]))
    assert other.status_code == 404  # another principal's session does not exist for them
    assert websocket_outcome(client, f"/ws/studio/{sessions['researcher']}",
                             bearer(tokens["demonstrator"])) == ("closed", 4404)
    mine = {s["id"] for s in client.get("/api/studio/sessions",
                                         headers=bearer(tokens["demonstrator"])).json()}
    assert sessions["demonstrator"] in mine
    assert not mine & {sessions["researcher"], sessions["admin"]}
    admin = client.get(f"/api/studio/sessions/{sessions['researcher']}", headers=bearer(tokens["admin"]))
    assert admin.status_code == 200
