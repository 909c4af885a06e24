"""Training runs: launch (also fixed-reward runs on another run's learned reward), list,
inspect, cancel, delete; metrics (JSON/CSV), live events (server-sent), logs, policies,
reward maps and the final policy's evaluation video."""

from __future__ import annotations

import asyncio
import json
import uuid
from typing import Annotated, Any, Literal

from fastapi import Depends, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse

from backend.api.auth import require
from backend.api.deps import QueryCount, RowId, StoreDep
from backend.api.errors import config_error_loc, invalid
from backend.api.schemas import (
    AlgorithmCatalogue,
    AlgorithmInfo,
    FixedRewardCreate,
    FixedRewardInfo,
    LogLine,
    PresetInfo,
    RunCreate,
    RunLaunched,
    RunList,
    RunPublic,
    RunStatus,
    RunUpdate,
    RunVideoInfo,
)
from backend.api.strict import finite_dumps, strict_router
from backend.core.csv_table import csv_text
from backend.store import NotFound, RunRecord, RunSpec
from backend.store.db import SQLITE_INT_MAX
from backend.store.demos import DemoValidationError, check_tags
from backend.store.runs import TERMINAL

router = strict_router(tags=["runs"], dependencies=[Depends(require("researcher"))])

#: Algorithms that learn without demonstrations.
DEMO_FREE = frozenset({"npg"})


def public(record: RunRecord) -> RunPublic:
    from backend.learn.reward_maps import reward_maps_available  # MuJoCo: not at app import

    values = record.to_dict()
    for key in ("lease_expires_at", "heartbeat_at"):
        values.pop(key)
    return RunPublic(**values, progress=record.progress,
                     reward_maps=reward_maps_available(record.algo, record.task))


@router.get("/api/algorithms", response_model=AlgorithmCatalogue, operation_id="list_algorithms",
            summary="Algorithms, their config schemas and named presets")
def list_algorithms() -> AlgorithmCatalogue:
    """Each algorithm's config schema (type, default, description and range of every field)
    and the named presets of the thesis's experiments. The dashboard builds its launch form
    from this."""
    from backend.learn.configs import CONFIG_CLASSES, PRESETS
    from backend.sim.tasks import task_names

    algorithms = [AlgorithmInfo(algo=algo, description=(cls.__doc__ or "").strip().splitlines()[0],
                                config_schema=cls.json_schema(), needs_demos=algo not in DEMO_FREE)
                  for algo, cls in CONFIG_CLASSES.items()]
    presets = [PresetInfo(name=name, algo=algo, overrides=values)
               for name, (algo, values) in PRESETS.items()]
    return AlgorithmCatalogue(algorithms=algorithms, presets=presets, tasks=list(task_names()))


def build_specs(body: RunCreate, store: Any, owner: str = "") -> list[RunSpec]:
    """Validate a launch request into run specs, raising 422s that name the bad field."""
    from backend.learn.configs import ALGORITHMS, PRESETS, ConfigError, make_config
    from backend.sim.tasks import load, task_names

    preset_overrides: dict[str, Any] = {}
    algo = body.algo
    if body.preset is not None:
        if body.preset not in PRESETS:
            raise invalid(["body", "preset"], f"unknown preset {body.preset!r}; expected one of "
                                              f"{', '.join(PRESETS)}")
        preset_algo, preset_overrides = PRESETS[body.preset]
        if algo is not None and algo != preset_algo:
            raise invalid(["body", "algo"], f"preset {body.preset!r} is {preset_algo}, not {algo}")
        algo = preset_algo
    if algo is None:
        raise invalid(["body", "algo"], "give an algorithm (algo) or a preset")
    if algo not in ALGORITHMS:
        raise invalid(["body", "algo"], f"unknown algorithm {algo!r}; expected one of {', '.join(ALGORITHMS)}")
    if body.task not in task_names():
        raise invalid(["body", "task"], f"unknown task {body.task!r}; expected one of {', '.join(task_names())}")
    try:
        task = load(body.task, **body.task_overrides)
    except (KeyError, ValueError, TypeError) as exc:
        raise invalid(["body", "task_overrides"], str(exc).strip('"')) from exc
    try:
        check_tags(body.tags)
    except DemoValidationError as exc:
        raise invalid(["body", "tags"], str(exc)) from exc
    if len(set(body.seeds)) != len(body.seeds):
        raise invalid(["body", "seeds"], f"duplicate seeds in {body.seeds}")
    configs = []
    for seed in body.seeds:
        try:
            configs.append(make_config(algo, {**preset_overrides, **body.config, "seed": seed}))
        except ConfigError as exc:
            loc = config_error_loc(exc, ["body", "config"])
            if loc[-1] == "seed":
                loc = ["body", "seeds"]
            raise invalid(loc, str(exc)) from exc
    try:
        # A dataset named without a version is pinned to its latest: the run cites exactly
        # what it trained on.
        selector = store.datasets.pin(body.demos)
        demo_ids = store.demos.select(body.task, selector, control=task.config.control)
    except (DemoValidationError, NotFound) as exc:
        raise invalid(["body", "demos"], str(exc)) from exc
    if not demo_ids and algo not in DEMO_FREE:
        raise invalid(["body", "demos"], f"selector {body.demos!r} selects no {body.task} demos "
                                         f"of {task.config.control} control; {algo} needs "
                                         f"demonstrations")
    group_id = uuid.uuid4().hex[:12]
    return [RunSpec(algo=algo, task=body.task, config=cfg.to_dict(), seed=cfg.seed,
                    demo_ids=demo_ids, iterations=int(getattr(cfg, "iterations", None)
                                                      or getattr(cfg, "epochs", 1)),
                    group_id=group_id, demo_selector=selector, preset=body.preset,
                    task_overrides=dict(body.task_overrides), name=body.name, owner=owner,
                    backend=body.backend, tags=list(body.tags), notes=body.notes)
            for cfg in configs]


def check_run_cap(store: Any, owner: str, adding: int, cap: int,
                  where: tuple[list[str], str] = (["body", "seeds"], "")) -> None:
    """422 `limit_exceeded` if queuing `adding` more runs would give `owner` more than `cap`
    queued or running runs; `where`: the error's location and a hint added to its message."""
    active = store.runs.count_active(owner) if owner else 0
    if owner and active + adding > cap:
        loc, hint = where
        raise invalid(loc, f"token {owner!r} may have at most {cap} queued or running runs "
                           f"({active} now, {adding} more asked){f': {hint}' if hint else ''}",
                      "limit_exceeded")


@router.post("/api/runs", response_model=RunLaunched, status_code=status.HTTP_201_CREATED,
             operation_id="launch_runs", summary="Launch a run per seed")
def launch_runs(body: RunCreate, store: StoreDep, request: Request) -> RunLaunched:
    """Validate the configuration against the algorithm's schema, resolve the demo selector to
    exact demo ids, and queue one run per seed (all in one group). Nothing is queued if any
    part is invalid (422 naming the field)."""
    owner = getattr(request.state, "principal_name", "")
    specs = build_specs(body, store, owner)
    check_run_cap(store, owner, len(specs), request.app.state.settings.max_queued_runs_per_token)
    ids = store.runs.create_many(specs)
    return RunLaunched(group_id=specs[0].group_id, runs=[public(store.runs.get(i)) for i in ids])


@router.get("/api/runs/{run_id}/fixed-reward", response_model=FixedRewardInfo,
            operation_id="get_run_fixed_reward", summary="The run in Table 5.1's terms")
def get_fixed_reward(run_id: RowId, store: StoreDep) -> FixedRewardInfo:
    """For an AIRL/GAIL run, the checkpoints whose learned reward a fresh policy can train on
    (the run page's choice); for a fixed-reward run (or an NPG control on the task's own
    reward), Table 5.1's figure and the best mean true return over its iterations so far —
    the experiment report's definitions (`backend.core.figures`)."""
    from backend.core.figures import best_mean_return, fixed_reward_figure
    from backend.learn.fixed_reward import REWARD_ALGOS

    record = store.runs.get(run_id)
    rows = store.runs.metrics(run_id)
    return FixedRewardInfo(
        run_id=run_id,
        reward_iterations=store.runs.reward_iterations(run_id) if record.algo in REWARD_ALGOS
        else [],
        figure=fixed_reward_figure(rows), best_mean_return=best_mean_return(rows),
        iterations=sum(r.get("return_max") is not None for r in rows))


def fixed_reward_specs(source: RunRecord, body: FixedRewardCreate, store: Any,
                       owner: str = "") -> list[RunSpec]:
    """Validate a fixed-reward launch from `source` (422 naming the bad value) into NPG run
    specs that train on its frozen learned reward (thesis 5.7)."""
    from backend.learn.fixed_reward import REWARD_ALGOS
    from backend.store import NotFound

    if source.algo not in REWARD_ALGOS:
        raise invalid(["path", "run_id"], f"run {source.id} is {source.algo}, which learns no "
                                          "reward; pick an AIRL or GAIL run")
    if body.iteration is None and source.status != "succeeded":
        raise invalid(["path", "run_id"], f"run {source.id} is {source.status}, so it has no "
                                          "final learned reward; wait for it to finish or give "
                                          "the iteration of one of its checkpoints")
    try:
        store.runs.reward_source(source.id, body.iteration)
    except NotFound as exc:
        raise invalid(["body", "iteration"], str(exc)) from exc
    kept = store.runs.artifact_iterations(source.id, "reward_model")
    if source.status in ("queued", "running") and body.iteration not in kept:
        # Only the latest checkpoint is kept: one without its reward_model is replaced as
        # the source trains on, before the new run could copy it.
        raise invalid(["body", "iteration"],
                      f"run {source.id} is {source.status} and keeps its learned reward at "
                      f"{', '.join(map(str, kept)) or 'no iteration yet'}, not at "
                      f"{body.iteration}")
    launch = RunCreate(algo="npg", task=source.task, task_overrides=dict(source.task_overrides),
                       config={**body.config, "iterations": body.iterations}, seeds=body.seeds,
                       demos=None, tags=list(body.tags),
                       name=body.name or f"fixed reward of #{source.id}"
                                         + (f" ({source.name})" if source.name else ""))
    specs = build_specs(launch, store, owner)
    for spec in specs:
        spec.reward_of = {"run_id": source.id, "iteration": body.iteration}
    return specs


@router.post("/api/runs/{run_id}/fixed-reward", response_model=RunLaunched,
             status_code=status.HTTP_201_CREATED, operation_id="launch_fixed_reward_runs",
             summary="Train from scratch on this run's learned reward (thesis 5.7)")
def launch_fixed_reward(run_id: RowId, body: FixedRewardCreate, store: StoreDep,
                        request: Request) -> RunLaunched:
    """Queue one NPG run per seed that trains a fresh policy from scratch on the frozen
    learned reward of this AIRL or GAIL run — g(s′) (or f) with its normalisation for AIRL,
    −log(1 − D) for GAIL — at its last checkpoint or `iteration`. The new runs' curves show
    the true task return and success; `reward_of` on them says what reward they used. Table
    5.1's figure is the mean over the iterations of `return_max` (each batch's best true
    episode return), averaged over seeds."""
    owner = getattr(request.state, "principal_name", "")
    specs = fixed_reward_specs(store.runs.get(run_id), body, store, owner)
    check_run_cap(store, owner, len(specs), request.app.state.settings.max_queued_runs_per_token)
    ids = store.runs.create_many(specs)
    return RunLaunched(group_id=specs[0].group_id, runs=[public(store.runs.get(i)) for i in ids])


@router.get("/api/runs", response_model=RunList, operation_id="list_runs", summary="List runs")
def list_runs(store: StoreDep, status_: Annotated[RunStatus | None, Query(alias="status")] = None,
              algo: str | None = None, task: str | None = None, group: str | None = None,
              ids: Annotated[str | None, Query(description="comma-separated run ids")] = None,
              tag: Annotated[str | None, Query(max_length=64, description="runs with this tag")] = None,
              q: Annotated[str | None, Query(max_length=200,
                                             description="text in the run's name")] = None,
              experiment: Annotated[int | None, Query(ge=0, le=SQLITE_INT_MAX,
                                                      description="runs of this experiment")] = None,
              limit: Annotated[int, Query(ge=1, le=1000)] = 200,
              offset: QueryCount = 0) -> RunList:
    """Newest first; filter by status, algorithm, task, group, ids, tag, name text or
    experiment."""
    id_list = None
    if ids:
        try:
            id_list = [int(x) for x in ids.split(",") if x.strip()]
        except ValueError as exc:
            raise invalid(["query", "ids"], f"bad run ids {ids!r}") from exc
    runs = store.runs.list(status=status_, algo=algo, task=task, group_id=group, ids=id_list,
                           tag=tag, search=q, experiment_id=experiment, limit=limit,
                           offset=offset)
    return RunList(runs=[public(r) for r in runs], count=len(runs))


@router.get("/api/runs/{run_id}", response_model=RunPublic, operation_id="get_run",
            summary="One run")
def get_run(run_id: RowId, store: StoreDep) -> RunPublic:
    return public(store.runs.get(run_id))


@router.patch("/api/runs/{run_id}", response_model=RunPublic, operation_id="update_run",
              summary="Rename a run, set its tags or notes")
def update_run(run_id: RowId, body: RunUpdate, store: StoreDep) -> RunPublic:
    """Only the fields given change; 422 names a bad tag."""
    try:
        return public(store.runs.update_info(run_id, name=body.name, tags=body.tags,
                                             notes=body.notes))
    except DemoValidationError as exc:  # the tag rules are the demos'
        raise invalid(["body", "tags"], str(exc)) from exc


@router.post("/api/runs/{run_id}/cancel", response_model=RunPublic, operation_id="cancel_run",
             summary="Cancel a run")
def cancel_run(run_id: RowId, store: StoreDep) -> RunPublic:
    """A queued run is cancelled at once; a running one stops within one iteration and keeps
    its metrics. 409 if the run already finished."""
    return public(store.runs.request_cancel(run_id))


@router.delete("/api/runs/{run_id}", status_code=status.HTTP_204_NO_CONTENT,
               operation_id="delete_run", summary="Delete a run and its data")
def delete_run(run_id: RowId, store: StoreDep) -> Response:
    """409 while it is running (cancel it first)."""
    store.runs.delete(run_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


def metrics_csv(rows: list[dict[str, Any]]) -> str:
    columns: list[str] = ["iteration"]
    for row in rows:
        columns.extend(k for k in row if k not in columns)
    return csv_text(columns, rows)


@router.get("/api/runs/{run_id}/metrics", operation_id="get_run_metrics",
            summary="Per-iteration metrics (JSON or CSV)",
            responses={200: {"content": {"application/json": {}, "text/csv": {}}}})
def get_metrics(run_id: RowId, store: StoreDep,
                format: Literal["json", "csv"] = "json",
                after: Annotated[int, Query(ge=-1, le=SQLITE_INT_MAX,
                                             description="only iterations after this")] = -1
                ) -> Response:
    """One row per iteration: success_rate, return_mean/min/max, learned_reward_mean/std,
    disc_loss, disc_accuracy, norm_mu, norm_sigma, entropy, kl, samples, wall_time_s, ..."""
    store.runs.get(run_id)
    rows = store.runs.metrics(run_id, after)
    if format == "csv":
        return Response(metrics_csv(rows), media_type="text/csv", headers={
            "Content-Disposition": f'attachment; filename="run-{run_id}-metrics.csv"'})
    return Response(finite_dumps({"run_id": run_id, "metrics": rows}),
                    media_type="application/json")


@router.get("/api/runs/{run_id}/events", operation_id="run_events",
            summary="Server-sent events: new metric rows and status changes",
            responses={200: {"content": {"text/event-stream": {}}}})
async def run_events(run_id: RowId, store: StoreDep, request: Request,
                     after: Annotated[int, Query(ge=-1, le=SQLITE_INT_MAX)] = -1
                     ) -> StreamingResponse:
    """`event: metric` with one metric row (JSON) per new iteration, `event: status` with the
    run (JSON) whenever it changes; the stream ends after the run reaches a final status.
    `after` skips iterations already shown (reconnecting clients)."""
    await run_in_threadpool(store.runs.get, run_id)  # 404 before the stream starts

    async def stream():
        last_iteration = after
        last_updated = None
        idle = 0
        while True:
            if await request.is_disconnected():
                return
            newest, updated = await run_in_threadpool(store.runs.versions, run_id)
            if newest < last_iteration:  # resumed from an earlier checkpoint
                last_iteration = min(last_iteration, newest)
            if newest > last_iteration:
                for row in await run_in_threadpool(store.runs.metrics, run_id, last_iteration):
                    last_iteration = row["iteration"]
                    yield f"event: metric\nid: {last_iteration}\ndata: {finite_dumps(row)}\n\n"
            if updated != last_updated:
                last_updated = updated
                current = await run_in_threadpool(store.runs.get, run_id)
                yield f"event: status\ndata: {public(current).model_dump_json()}\n\n"
                if current.status in TERMINAL:
                    yield "event: end\ndata: {}\n\n"
                    return
            idle += 1
            if idle % 30 == 0:
                yield ": keep-alive\n\n"
            await asyncio.sleep(0.5)

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


@router.get("/api/runs/{run_id}/logs", response_model=list[LogLine], operation_id="get_run_logs",
            summary="Log lines of a run")
def get_logs(run_id: RowId, store: StoreDep, after: QueryCount = 0) -> list[LogLine]:
    store.runs.get(run_id)
    return [LogLine(**row) for row in store.runs.logs(run_id, after)]


POLICY_KINDS = {"final": "policy_final", "best": "policy_best", "latest": "policy_latest"}
PolicyFormat = Annotated[
    Literal["state_dict", "torchscript", "onnx", "torch_export"],
    Query(description=(
        "`state_dict` (default): the `torch.save`d policy file (`format`, `version`, `task`, "
        "`architecture`, `state_dict`, `metadata`), readable with `torch.load(f, "
        "weights_only=True)`. The other three map a (B, obs_dim) float32 observation batch to "
        "the (B, act_dim) float32 mean action, normalisation included, without DexStudio: "
        "`onnx` (`.onnx`, opset 20, input `observation`, output `action`, batch size free; "
        "runs in onnxruntime without torch), `torch_export` (`.pt2`: "
        "`torch.export.load(f).module()`), `torchscript` (`.ts.pt`: `torch.jit.load`; torch "
        "warns that TorchScript is deprecated)."))]
PolicyWhich = Annotated[Literal["final", "best", "latest"], Query(description=(
    "final, best (highest evaluation success) or latest (last checkpoint, available while "
    "the run is running)"))]


def policy_download(store: Any, run_id: int, fmt: str, which: str) -> Response:
    """A run's stored policy as a download, converted to `fmt` unless it is `state_dict`."""
    from backend.learn.export import PORTABLE_FORMATS, convert_policy

    store.runs.get(run_id)
    data, _, iteration = store.runs.get_artifact(run_id, POLICY_KINDS[which])
    suffix = ".pt"
    if fmt != "state_dict":
        data, suffix = convert_policy(data, fmt), PORTABLE_FORMATS[fmt][1]
    return Response(data, media_type="application/octet-stream", headers={
        "Content-Disposition": f'attachment; filename="run-{run_id}-{which}-policy{suffix}"',
        "X-Policy-Iteration": str(iteration)})


@router.get("/api/runs/{run_id}/policy", operation_id="download_run_policy",
            summary="Download the run's policy",
            responses={200: {"content": {"application/octet-stream": {}}}})
def download_policy(run_id: RowId, store: StoreDep, format: PolicyFormat = "state_dict",
                    which: PolicyWhich = "final") -> Response:
    """The run's policy file, or its mean action as ONNX, torch.export or TorchScript
    (`format`). The `X-Policy-Iteration` header says which training iteration it is from."""
    return policy_download(store, run_id, format, which)


@router.get("/api/runs/{run_id}/reward-map", operation_id="get_run_reward_map",
            summary="Learned reward over object positions (AIRL/GAIL)")
def get_reward_map(run_id: RowId, store: StoreDep,
                   iteration: Annotated[int | None, Query(ge=0, le=SQLITE_INT_MAX)] = None
                   ) -> dict[str, Any]:
    """The learned reward on an xy grid around the target at the target's height, and versus
    object–target distance (thesis fig. 6.1), for the latest or the given checkpoint
    iteration. `iterations` lists every iteration with a map."""
    store.runs.get(run_id)
    data, _, it = store.runs.get_artifact(run_id, "reward_map", iteration)
    body = json.loads(data)
    body.update(run_id=run_id, iteration=it,
                iterations=store.runs.artifact_iterations(run_id, "reward_map"))
    return body


@router.get("/api/runs/{run_id}/reward-demos", operation_id="get_run_reward_along_demos",
            summary="Learned reward along the training demos (AIRL)")
def get_reward_along_demos(run_id: RowId, store: StoreDep,
                           iteration: Annotated[int | None, Query(ge=0, le=SQLITE_INT_MAX)] = None
                           ) -> dict[str, Any]:
    """The learned state reward g(s) over each training demo's time steps at the latest (or
    the given) checkpoint: `demos` [{demo_id, success, steps, reward}], and per group
    (`successful`, `failed`) the mean over the fraction of the episode. A reward that rises
    towards the goal on successful demos and stays low on failed ones is one the generator
    can follow; a flat one, or one that pays failed demos as much, is why an AIRL run does not
    learn. AIRL runs only (any task); `iterations` lists the checkpoints that have it."""
    store.runs.get(run_id)
    data, _, it = store.runs.get_artifact(run_id, "reward_demos", iteration)
    body = json.loads(data)
    body.update(run_id=run_id, iteration=it,
                iterations=store.runs.artifact_iterations(run_id, "reward_demos"))
    return body


def video_info(store: Any, run_id: int) -> tuple[RunVideoInfo, bytes]:
    """(what the run's video is or why it is missing, its WebM bytes or b"")."""
    run = store.runs.get(run_id)
    try:
        data, meta, iteration = store.runs.get_artifact(run_id, "video")
    except NotFound:
        if run.status not in TERMINAL:
            reason = f"run {run_id} is {run.status}: its worker renders the video when it finishes"
        elif run.status != "succeeded":
            reason = f"run {run_id} {run.status}: videos are rendered for finished runs only"
        else:
            reason = (f"run {run_id} finished without a video: its worker had "
                      "DEXSTUDIO_RUN_VIDEO_EPISODES=0, or predates run videos")
        return RunVideoInfo(run_id=run_id, available=False, reason=reason), b""
    if meta.get("error") or not data:
        reason = f"rendering failed on the worker: {meta.get('error', 'empty video')}"
        return RunVideoInfo(run_id=run_id, available=False, reason=reason, iteration=iteration), b""
    fields = {k: meta[k] for k in RunVideoInfo.model_fields if k in meta}
    return RunVideoInfo(**{**fields, "run_id": run_id, "available": True, "iteration": iteration,
                           "url": f"/api/runs/{run_id}/video"}), data


@router.get("/api/runs/{run_id}/video/info", response_model=RunVideoInfo,
            operation_id="get_run_video_info", summary="Whether the run has its evaluation video")
def get_video_info(run_id: RowId, store: StoreDep) -> RunVideoInfo:
    """A finished run's worker renders the final policy's first evaluation episodes (mean
    action, from the run's own evaluation initial states) into a video; rendering never
    fails the run. `available` false: `reason` says why (not finished yet, failed or
    cancelled, the worker could not render and how)."""
    return video_info(store, run_id)[0]


@router.get("/api/runs/{run_id}/video", operation_id="download_run_video",
            summary="The final policy's evaluation episodes as a video (WebM)",
            responses={200: {"content": {"video/webm": {}}},
                       404: {"description": "no video; the detail says why"}})
def download_video(run_id: RowId, store: StoreDep) -> Response:
    """WebM (VP8) of the final policy's evaluation episodes, one after another, each
    captioned with its number, success and return; `X-Video-Successes` lists each
    episode's success (1/0). 404 naming the reason when there is none (see `/video/info`)."""
    info, data = video_info(store, run_id)
    if not info.available:
        raise NotFound(info.reason or f"run {run_id} has no video")
    return Response(data, media_type="video/webm", headers={
        "Content-Disposition": f'inline; filename="run-{run_id}-evaluation.webm"',
        "X-Video-Iteration": str(info.iteration), "X-Video-Episodes": str(info.episodes),
        "X-Video-Successes": ",".join(str(int(s)) for s in info.successes),
        "X-Video-Camera": str(info.camera)})
