"""Runs recorded by a researcher's own training script: create the run, send its metrics per
iteration, upload its policy, end it — the same run record, curves and downloads the
dashboard shows for runs the workers execute (`backend.client.Client` wraps these routes).

The run is created running and held by a run key that only the creator receives: every later
write presents it (`X-Run-Key`) and is fenced on it exactly as a worker's writes are fenced on
its lease. A script that stops sending lets the lease (`lease_seconds`, renewed by each write)
run out, and the run is then marked failed with what it sent kept.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import re
import secrets
import sqlite3
import uuid
from collections.abc import Iterator
from typing import Annotated, Any, Literal

from fastapi import Depends, Header, Query, Request, status
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field

from backend.api.auth import require
from backend.api.deps import RowId, StoreDep
from backend.api.errors import invalid
from backend.api.routes.runs import POLICY_KINDS, check_run_cap, public
from backend.api.schemas import RunPublic
from backend.api.strict import strict_router
from backend.store import LeaseLost, RunSpec, RunStateError
from backend.store.runs import check_notes

router = strict_router(tags=["runs"], dependencies=[Depends(require("researcher"))])

ALGO_LABEL = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,39}$")
METRIC_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_.]{0,63}$")
# No length rule here: a key of the wrong shape is a key that does not hold the run (409,
# as any other wrong key), not a validation message about its length.
RunKey = Annotated[str, Header(alias="X-Run-Key",
                               description="the run key returned when the run was created")]


def client_id(run_key: str) -> str:
    """The holder id a run key stands for (the store keeps the hash, never the key)."""
    return "client-" + hashlib.sha256(run_key.encode()).hexdigest()[:24]


class RecordedRunCreate(BaseModel):
    """A run a script trains itself and records here."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": [
        {"task": "relocate", "algo": "my-sac", "name": "sac baseline", "seed": 0,
         "iterations": 50, "config": {"lr": 3e-4}, "tags": ["baseline"]}]})

    task: str = Field(..., description="relocate, door, hammer or pen (what the policy acts in)")
    task_overrides: dict[str, Any] = Field(default_factory=dict,
                                           description="the task settings the script trained "
                                                       "with, e.g. {\"control\": \"velocity\"} "
                                                       "(GET /api/settings)")
    algo: str = Field(..., description="the algorithm's label, e.g. dapg or my-sac "
                                       "(1-40 letters, digits, _ . + -)")
    name: str = Field("", max_length=200)
    seed: int = Field(0, ge=0, le=2**31 - 1)
    iterations: int = Field(..., ge=1, le=1_000_000, description="planned iterations (progress)")
    config: dict[str, Any] = Field(default_factory=dict, description="the script's settings, "
                                                                     "shown on the run page")
    demo_ids: list[int] = Field(default_factory=list, max_length=100_000,
                                description="stored demos the script trained on, if any")
    tags: list[str] = Field(default_factory=list, max_length=32)
    notes: str = Field("", max_length=10_000)
    group_id: str | None = Field(None, max_length=64,
                                 description="group several seeds of one experiment")
    lease_seconds: float = Field(600.0, ge=30.0, le=86_400.0,
                                 description="the run fails if no write comes for this long")


class RecordedRunCreated(BaseModel):
    run: RunPublic
    run_key: str = Field(description="present as X-Run-Key on every later write; "
                                     "shown only here")


class MetricsBatch(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    metrics: list[dict[str, Any]] = Field(..., min_length=1, max_length=1000, description=(
        "one record per iteration, each with `iteration` (1, 2, ...) and numbers (or null) "
        "such as success_rate, return_mean, ... (GET /api/runs/{id}/metrics lists the "
        "dashboard's names; others are kept and downloadable too)"))


class MetricsAccepted(BaseModel):
    iteration: int = Field(description="the run's last recorded iteration")
    cancel_requested: bool = Field(description="someone pressed Cancel: stop and end the run "
                                               "with status cancelled")


class RecordedRunEnd(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    status: Literal["succeeded", "failed", "cancelled"]
    error: str | None = Field(None, max_length=2000)


def _check_metric(index: int, record: dict[str, Any], after: int) -> tuple[int, dict[str, Any]]:
    loc = ["body", "metrics", index]
    iteration = record.get("iteration")
    if isinstance(iteration, bool) or not isinstance(iteration, int) or iteration < 1:
        raise invalid([*loc, "iteration"], f"iteration must be an integer >= 1, got {iteration!r}")
    if iteration <= after:
        raise invalid([*loc, "iteration"], f"iteration {iteration} is not after the run's last "
                                           f"recorded iteration {after}")
    clean: dict[str, Any] = {}
    for key, value in record.items():
        if not isinstance(key, str) or not METRIC_NAME.match(key):
            raise invalid([*loc, str(key)], f"bad metric name {key!r}")
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)
                                  or not math.isfinite(value)):
            raise invalid([*loc, key], f"metric {key} must be a finite number or null, "
                                       f"got {value!r}")
        clean[key] = value
    return iteration, clean


@router.post("/api/runs/record", response_model=RecordedRunCreated,
             status_code=status.HTTP_201_CREATED, operation_id="record_run",
             summary="Start recording a run trained by your own script")
def create_recorded_run(body: RecordedRunCreate, store: StoreDep,
                        request: Request) -> RecordedRunCreated:
    """Creates the run (status running, backend external: no worker executes it) and returns
    its run key. Then: `POST /api/runs/{id}/record/metrics` per iteration, `PUT
    /api/runs/{id}/record/policy`, `POST /api/runs/{id}/record/end`."""
    from backend.sim.tasks import load, task_names

    if body.task not in task_names():
        raise invalid(["body", "task"], f"unknown task {body.task!r}; expected one of "
                                        f"{', '.join(task_names())}")
    try:
        load(body.task, **body.task_overrides)
    except (KeyError, ValueError, TypeError) as exc:
        raise invalid(["body", "task_overrides"], str(exc).strip('"')) from exc
    if not ALGO_LABEL.match(body.algo):
        raise invalid(["body", "algo"], f"bad algorithm label {body.algo!r}: 1-40 letters, "
                                        "digits, _ . + -")
    try:
        check_notes(body.notes)
    except ValueError as exc:
        raise invalid(["body", "notes"], str(exc)) from exc
    missing = sorted(set(body.demo_ids) - {r.id for r in store.demos.list(ids=body.demo_ids)})
    if missing:
        raise invalid(["body", "demo_ids"], f"no stored demos with ids {missing[:10]}")
    owner = getattr(request.state, "principal_name", "")
    # A recorded run holds a lease and a stored config: it counts against the token's quota.
    check_run_cap(store, owner, 1, request.app.state.settings.max_queued_runs_per_token,
                  (["body"], "end a recorded run (POST /api/runs/{id}/record/end) first"))
    run_key = secrets.token_urlsafe(24)
    spec = RunSpec(algo=body.algo, task=body.task, config=body.config, seed=body.seed,
                   demo_ids=list(body.demo_ids), iterations=body.iterations,
                   group_id=body.group_id or uuid.uuid4().hex[:12], name=body.name,
                   owner=owner, tags=list(body.tags),
                   notes=body.notes, task_overrides=dict(body.task_overrides))
    run_id = store.runs.create_recorded(spec, client_id(run_key), body.lease_seconds)
    return RecordedRunCreated(run=public(store.runs.get(run_id)), run_key=run_key)


@contextlib.contextmanager
def _held(run_id: int) -> Iterator[None]:
    """A write with a key that does not hold the run is a conflict (409), not a store error."""
    try:
        yield
    except LeaseLost as exc:
        raise RunStateError(f"this run key does not hold run {run_id} (the run ended, its "
                            "lease expired, or the key is another run's)") from exc


@router.post("/api/runs/{run_id}/record/metrics", response_model=MetricsAccepted,
             operation_id="record_run_metrics", summary="Add metric records to a recorded run")
def add_recorded_metrics(run_id: RowId, body: MetricsBatch, store: StoreDep, run_key: RunKey,
                         lease_seconds: Annotated[float, Query(ge=30.0, le=86_400.0)] = 600.0,
                         ) -> MetricsAccepted:
    """Iterations must increase (1, 2, ...; a gap is allowed). Renews the lease; 409 if the
    key does not hold the run (ended, expired, or another run's key)."""
    record = store.runs.get(run_id)
    holder = client_id(run_key)
    last = record.iteration
    checked = []
    for index, metrics in enumerate(body.metrics):
        iteration, clean = _check_metric(index, metrics, last)
        checked.append((iteration, clean))
        last = iteration
    cancel = False
    for iteration, clean in checked:
        try:
            with _held(run_id):
                cancel = store.runs.add_metrics(run_id, holder, iteration, clean, lease_seconds)
        except sqlite3.IntegrityError as exc:  # the same iteration sent twice at once
            raise RunStateError(f"iteration {iteration} of run {run_id} is already "
                                "recorded") from exc
    return MetricsAccepted(iteration=last, cancel_requested=cancel)


@router.put("/api/runs/{run_id}/record/policy", response_model=RunPublic,
            operation_id="record_run_policy", summary="Upload a recorded run's policy",
            openapi_extra={"requestBody": {"required": True, "content": {
                "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}}})
async def put_recorded_policy(run_id: RowId, request: Request, store: StoreDep, run_key: RunKey,
                              which: Literal["final", "best", "latest"] = "final",
                              iteration: Annotated[int | None, Query(ge=0, le=2**31 - 1)] = None,
                              success_rate: Annotated[float | None, Query(ge=0.0, le=1.0)] = None,
                              lease_seconds: Annotated[float, Query(ge=30.0, le=86_400.0)] = 600.0,
                              ) -> RunPublic:
    """The body is a DexStudio policy file (`torch.save` of `policy_to_dict`, what
    `GET /api/runs/{id}/policy` downloads); its observation and action sizes must be the
    task's. Then it is downloadable (state dict, TorchScript) like a worker's policy."""
    limit = int(request.app.state.settings.max_upload_mb * 1024 * 1024)
    data = await request.body()
    if not data:
        raise invalid(["body"], "empty body: send the policy file's bytes")
    if len(data) > limit:
        raise invalid(["body"], f"policy file of {len(data)} bytes is over the {limit}-byte limit")
    return await run_in_threadpool(_store_policy, store, run_id, client_id(run_key), which,
                                   data, iteration, success_rate, lease_seconds)


def _store_policy(store: Any, run_id: int, holder: str, which: str, data: bytes,
                  iteration: int | None, success_rate: float | None,
                  lease_seconds: float) -> RunPublic:
    from backend.learn.export import (
        PolicyFileError,
        policy_bytes,
        policy_from_dict,
        read_policy_file,
    )
    from backend.sim.tasks import load

    # The key first: bytes from someone who does not hold the run are not even parsed.
    with _held(run_id):
        store.runs.heartbeat(run_id, holder, lease_seconds)
    record = store.runs.get(run_id)
    task = load(record.task, **record.task_overrides)
    try:
        # The declared sizes are checked against the task and the file's own tensors before
        # a network is built (a tiny file declaring huge layers is refused, not allocated).
        policy = policy_from_dict(
            read_policy_file(data, source="the body"), obs_dim=task.obs_dim,
            act_dim=task.act_dim, needed_by=f"task {record.task} ({task.config.control} control)")
    except PolicyFileError as exc:
        raise invalid(["body"], str(exc)) from exc
    at = max(record.iteration, 0) if iteration is None else iteration
    meta = {"iteration": at, "success_rate": success_rate, "algo": record.algo,
            "task": record.task, "obs_dim": policy.obs_dim, "act_dim": policy.act_dim}
    with _held(run_id):
        store.runs.put_artifact(run_id, holder, POLICY_KINDS[which], at,
                                policy_bytes(policy, record.task, meta), meta, lease_seconds,
                                replace_kind=True)
    return public(store.runs.get(run_id))


@router.post("/api/runs/{run_id}/record/end", response_model=RunPublic,
             operation_id="end_recorded_run", summary="End a recorded run")
def end_recorded_run(run_id: RowId, body: RecordedRunEnd, store: StoreDep,
                     run_key: RunKey) -> RunPublic:
    """Sets the final status (and the error of a failed run). 409 if the key does not hold
    the run."""
    with _held(run_id):
        store.runs.finish(run_id, client_id(run_key), body.status, error=body.error)
    return public(store.runs.get(run_id))
