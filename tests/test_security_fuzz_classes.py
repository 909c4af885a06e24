"""The hostile-input classes generated from the OpenAPI schema, not listed by hand.

For every operation of the live schema (in-process, as an admin), Hypothesis draws:
- **numbers no float or SQLite integer holds** — integers beyond ±2⁶³, floats beyond 1e308,
  NaN and ±Infinity — into every numeric field of every JSON body (nested objects and list
  items included): the answer is a 422 whose `loc` names that field, and nothing is stored;
  into every numeric query or path parameter: never a 5xx;
- **formula prefixes** (`=`, `+`, `-`, `@`, tab, CR) in every name that reaches a CSV (run,
  experiment and variant names; metric names): the CSVs hold no cell a spreadsheet would run;
- **declared sizes** in uploaded policy files (hidden layers, observation and action sizes up
  to 10⁹): refused without a network being built.

`make test` runs `DEXSTUDIO_FUZZ_EXAMPLES` (default 8) examples per class and operation;
`make fuzz` runs 100.
"""

from __future__ import annotations

import csv
import io
import json
import os
from typing import Any

import pytest
import torch
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from backend.api.app import create_app
from backend.core.config import Settings
from backend.core.csv_table import FORMULA_PREFIXES, PLAIN_NUMBER
from backend.learn.export import policy_to_dict
from backend.learn.networks import GaussianMLPPolicy
from tests.helpers.data import door_database, role_tokens

EXAMPLES = int(os.environ.get("DEXSTUDIO_FUZZ_EXAMPLES") or 8)
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=False,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])

#: JSON number literals that no 64-bit float or SQLite integer holds.
HOSTILE_NUMBERS = st.one_of(
    st.integers(min_value=2**63, max_value=2**200).map(str),
    st.integers(min_value=-(2**200), max_value=-(2**63) - 1).map(str),
    st.integers(min_value=309, max_value=100_000).map(lambda e: f"1e{e}"),
    st.integers(min_value=309, max_value=100_000).map(lambda e: f"-2.5E+{e}"),
    st.sampled_from(["NaN", "Infinity", "-Infinity"]),
)
FORMULA = st.tuples(st.sampled_from(["=", "+", "-", "@", "\t", "\r"]),
                    st.text(st.characters(codec="utf-8", exclude_categories=["Cs", "Cc"]),
                            min_size=1, max_size=30)).map("".join)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    db = tmp_path_factory.mktemp("fuzz-classes") / "f.sqlite"
    store = door_database(db, keep=3)
    tokens = role_tokens(store)
    app = create_app(Settings(db=db, auth=True, workers=0, max_queued_runs_per_token=10_000))
    with TestClient(app, raise_server_exceptions=False) as client:
        client.headers["Authorization"] = f"Bearer {tokens['admin']}"
        yield client, store, app.openapi()
    store.close()


# ====================================================================== schema walking
def _resolve(spec: dict, schema: dict) -> dict:
    while "$ref" in schema:
        schema = spec["components"]["schemas"][schema["$ref"].rsplit("/", 1)[-1]]
    return schema


def numeric_paths(spec: dict, schema: dict, path: tuple = (), depth: int = 0) -> list[tuple]:
    """Paths (keys and list indices) of every integer/number field of a JSON schema."""
    schema = _resolve(spec, schema)
    if depth > 6:
        return []
    found: list[tuple] = []
    for option in schema.get("anyOf", []) + schema.get("oneOf", []) + schema.get("allOf", []):
        found += numeric_paths(spec, option, path, depth + 1)
    kind = schema.get("type")
    if kind in ("integer", "number"):
        found.append(path)
    if kind == "array":  # tuples (prefixItems) and lists (items)
        first = (schema.get("prefixItems") or [schema.get("items") or {}])[0]
        found += numeric_paths(spec, first, (*path, 0), depth + 1)
    for name, sub in schema.get("properties", {}).items():
        found += numeric_paths(spec, sub, (*path, name), depth + 1)
    extra = schema.get("additionalProperties")
    if isinstance(extra, dict) and extra:
        found += numeric_paths(spec, extra, (*path, "x"), depth + 1)
    return list(dict.fromkeys(found))


def json_operations(spec: dict) -> list[tuple[str, str, tuple]]:
    """(method, path, field path) of every numeric field of every JSON request body."""
    cases = []
    for url, operations in spec["paths"].items():
        for method, op in operations.items():
            content = op.get("requestBody", {}).get("content", {})
            if "application/json" in content:
                for field in numeric_paths(spec, content["application/json"]["schema"]):
                    cases.append((method.upper(), url, field))
    return cases


def with_literal(path: tuple, literal: str) -> str:
    """A JSON text with `literal` (raw, unquoted) at `path` and nothing else."""
    marker = "\u0000hostile\u0000"
    body: Any = marker
    for key in reversed(path):
        body = [body] if isinstance(key, int) else {key: body}
    return json.dumps(body).replace(json.dumps(marker), literal)


def _fill(url: str) -> str:
    return url.replace("{session_id}", "nosuchsession").replace("{token_id}", "1") \
        .replace("{demo_id}", "1").replace("{run_id}", "1").replace("{experiment_id}", "1")


def test_the_schema_walk_finds_the_numeric_fields_it_must(env):
    _, _, spec = env
    cases = {(m, u, f) for m, u, f in json_operations(spec)}
    assert ("POST", "/api/runs", ("seeds", 0)) in cases
    assert ("POST", "/api/runs/record", ("lease_seconds",)) in cases
    assert ("POST", "/api/studio/sessions/{session_id}/teleop", ("position", 0)) in cases
    assert len(cases) >= 25, len(cases)


# ====================================================================== numbers in bodies
@FUZZ
@given(data=st.data())
def test_no_json_body_takes_a_number_sqlite_or_floats_cannot_hold(env, data):
    client, store, spec = env
    method, url, field = data.draw(st.sampled_from(json_operations(spec)), label="field")
    literal = data.draw(HOSTILE_NUMBERS, label="number")
    before = (store.runs.count_active("t-admin"), store.demos.count(),
              len(store.experiments.list()) if hasattr(store, "experiments") else 0)
    response = client.request(method, _fill(url), content=with_literal(field, literal),
                              headers={"Content-Type": "application/json",
                                       "X-Run-Key": "k" * 32})
    assert response.status_code == 422, (method, url, field, literal, response.text[:500])
    error = response.json()["detail"][0]
    assert error["loc"] == ["body", *field], (method, url, field, error)
    assert len(response.content) < 4_000
    after = (store.runs.count_active("t-admin"), store.demos.count(),
             len(store.experiments.list()) if hasattr(store, "experiments") else 0)
    assert after == before


# ====================================================================== numbers in parameters
def numeric_parameters(spec: dict) -> list[tuple[str, str, str, str]]:
    out = []
    for url, operations in spec["paths"].items():
        for method, op in operations.items():
            if op.get("operationId") == "run_events":
                continue  # a stream that stays open while its run lives
            for param in op.get("parameters", []):
                kinds = [_resolve(spec, s).get("type") for s in
                         [param.get("schema", {}), *param.get("schema", {}).get("anyOf", [])]]
                if {"integer", "number"} & set(kinds):
                    out.append((method.upper(), url, param["in"], param["name"]))
    return out


@FUZZ
@given(data=st.data())
def test_no_numeric_parameter_beyond_int64_or_floats_gets_a_server_error(env, data):
    client, _, spec = env
    method, url, where, name = data.draw(st.sampled_from(numeric_parameters(spec)), label="param")
    literal = data.draw(HOSTILE_NUMBERS, label="number")
    target = _fill(url)
    params = {}
    if where == "path":
        target = url.replace("{" + name + "}", literal)
        target = _fill(target)
    else:
        params[name] = literal
    response = client.request(method, target, params=params,
                              headers={"X-Run-Key": "k" * 32}, content=b"")
    assert response.status_code < 500, (method, target, params, response.status_code,
                                        response.text[:300])


# ====================================================================== CSV cells
@FUZZ
@given(run_name=FORMULA, experiment_name=FORMULA, variant_name=FORMULA, metric=FORMULA)
def test_no_csv_cell_is_a_formula_whatever_the_names(env, run_name, experiment_name,
                                                     variant_name, metric):
    client, store, _ = env
    launched = client.post("/api/experiments", json={
        "name": experiment_name, "tasks": ["door"], "seeds": [1], "demos": "ids:1",
        "iterations": 1, "variants": [{"name": variant_name, "preset": "BC"}]})
    cells: list[str] = []
    if launched.status_code == 201:
        report = client.get(f"/api/experiments/{launched.json()['id']}/report",
                            params={"format": "csv"})
        cells += [c for row in csv.reader(io.StringIO(report.text, newline="")) for c in row]
    created = client.post("/api/runs/record", json={"task": "door", "algo": "script",
                                                    "iterations": 1, "name": run_name})
    assert created.status_code == 201, created.text
    run_id, key = created.json()["run"]["id"], created.json()["run_key"]
    # Metric names are checked ([A-Za-z_]…): a formula one is refused, a value is a number.
    refused = client.post(f"/api/runs/{run_id}/record/metrics", headers={"X-Run-Key": key},
                          json={"metrics": [{"iteration": 1, metric: 1.0}]})
    assert refused.status_code == 422
    client.post(f"/api/runs/{run_id}/record/metrics", headers={"X-Run-Key": key},
                json={"metrics": [{"iteration": 1, "loss": -1.5}]})
    metrics = client.get(f"/api/runs/{run_id}/metrics", params={"format": "csv"})
    cells += [c for row in csv.reader(io.StringIO(metrics.text, newline="")) for c in row]
    client.post(f"/api/runs/{run_id}/record/end", headers={"X-Run-Key": key},
                json={"status": "cancelled"})
    for run in store.runs.list(status="queued"):
        store.runs.request_cancel(run.id)
    # Text a spreadsheet reads as a number ("+0", "-1.5") is no formula and stays as it is.
    assert not [c for c in cells if c.startswith(FORMULA_PREFIXES) and not PLAIN_NUMBER.match(c)]


# ====================================================================== declared sizes
@FUZZ
@given(hidden=st.lists(st.integers(min_value=1, max_value=10**9), min_size=1, max_size=40),
       obs_dim=st.integers(min_value=1, max_value=10**9),
       act_dim=st.integers(min_value=1, max_value=10**9))
def test_no_declared_size_in_a_policy_upload_is_allocated(env, monkeypatch, hidden, obs_dim,
                                                          act_dim):
    import backend.learn.export as export

    client, _, _ = env
    built: list[Any] = []
    real = export.policy_from_architecture
    monkeypatch.setattr(export, "policy_from_architecture",
                        lambda arch: built.append(arch) or real(arch))
    data = policy_to_dict(GaussianMLPPolicy(39, 30, (4,)), task="door")
    data["architecture"].update(hidden=hidden, obs_dim=obs_dim, act_dim=act_dim)
    buffer = io.BytesIO()
    torch.save(data, buffer)
    created = client.post("/api/runs/record", json={"task": "door", "algo": "script",
                                                    "iterations": 1})
    assert created.status_code == 201, created.text
    run_id, key = created.json()["run"]["id"], created.json()["run_key"]
    response = client.put(f"/api/runs/{run_id}/record/policy", content=buffer.getvalue(),
                          headers={"X-Run-Key": key})
    client.post(f"/api/runs/{run_id}/record/end", headers={"X-Run-Key": key},
                json={"status": "cancelled"})
    # The declared sizes never match the 4-unit tensors in the file (or the door task's 39
    # → 28): refused, and nothing was built from them.
    assert response.status_code == 422, response.text[:300]
    assert built == []
