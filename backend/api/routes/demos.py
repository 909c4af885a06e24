"""Demonstrations: list/filter, metadata, download (DAPG pickle / NPZ / JSON / Minari dataset),
bulk export, upload (all-or-nothing import), tags/notes, delete, per-demo trajectory series
for plots, and a video of the demo (rendered on first request, cached: backend/api/videos.py)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import (
    Depends,
    File,
    Form,
    HTTPException,
    Query,
    Request,
    Response,
    UploadFile,
    status,
)
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field

from backend.api.auth import require
from backend.api.deps import QueryCount, RowId, StoreDep
from backend.api.errors import invalid
from backend.api.strict import strict_router
from backend.store import DemoRecord
from backend.store.demos import ORDER_COLUMNS, DemoValidationError
from backend.store.formats import EXTENSIONS, MEDIA_TYPES, detect_format

router = strict_router(tags=["demos"])
READ = [Depends(require("demonstrator"))]  # demo metadata: everyone who records
FULL = [Depends(require("researcher"))]  # downloads and changes

Format = Literal["dapg", "npz", "json"]  # what an upload may be
# Downloads also come as a Minari dataset (zipped folder). Uploads of those are refused on
# purpose: backend/store/formats.py says why; `dexstudio demos import FOLDER` reads them.
ExportFormat = Annotated[Literal["dapg", "npz", "json", "minari", "lerobot"], Query(description=(
    "`dapg`: DAPG pickle; `npz` / `json`: DexStudio's lossless formats; `minari`: a zip of a "
    "Minari dataset folder `<dataset_id>/data/...` (HDF5, the layout of D4RL's Adroit "
    "datasets): unzip it into a Minari datasets root and `minari.load_dataset(dataset_id)`; "
    "`lerobot`: a zip of a LeRobotDataset v3.0 folder `<task>-demos/{meta,data,videos}/...` "
    "(Parquet frames at the 100 Hz control rate, episode and task metadata, an MP4 of the "
    "studio camera unless `video=false`)"))]
LeRobotVideo = Annotated[bool, Query(description=(
    "format=lerobot: include `observation.images.studio`, one 320×240 frame a step drawn by "
    "the renderer (takes a few seconds per 1,000 steps); false: state, action, reward only"))]
DatasetId = Annotated[str | None, Query(
    max_length=200, description="format=minari: the dataset id, `(namespace/)name-v<version>` "
                                "(default `dexstudio/<task>/demos-v0`)")]
#: What GET /api/demos/{id}/video offers besides the configured default size and rate.
VIDEO_SIZES = ("160x120", "320x240", "640x480")
VIDEO_FPS = (25.0, 50.0)


class DemoPublic(BaseModel):
    """A stored demonstration's metadata."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": 12, "task": "door", "demonstrator": "dapg-human", "source": "import",
        "control_mode": "position", "pso_enabled": False, "pso_settings": {}, "pso_steps": 0,
        "length": 271, "obs_dim": 39, "act_dim": 28, "success": True, "success_steps": 70,
        "score": 1101.2, "has_keypoints": False, "init_state": {}, "tags": ["clean"],
        "notes": "", "extra": {}, "created_at": "2026-12-12T07:00:00.000+00:00"}]})

    id: int
    task: str
    demonstrator: str
    source: str = Field(description="how it was made: import, studio, stream, webcam, teleop, "
                        "synthetic, retarget, policy (rolled out by a policy) or replay (a "
                        "stored demo's actions re-simulated here; `extra.replay_of` names it)")
    control_mode: str
    pso_enabled: bool
    pso_settings: dict[str, Any]
    pso_steps: int
    length: int
    obs_dim: int
    act_dim: int
    success: bool | None
    success_steps: int
    score: float
    has_keypoints: bool
    init_state: dict[str, Any]
    tags: list[str]
    notes: str
    extra: dict[str, Any]
    created_at: str
    rating: int | None = Field(None, description="a person's 1-5 rating of the take")
    quality: dict[str, Any] | None = Field(None, description=(
        "does the take train: `verdict` good | trim | re-record, a `summary` in plain words "
        "and the `checks` (success, reach, hold, tracking, jitter) with hints; null for demos "
        "stored before reports existed (`dexstudio demos quality --recompute`)"))


class DemoPage(BaseModel):
    demos: list[DemoPublic]
    total: int = Field(description="demos matching the filters (all pages)")
    limit: int
    offset: int


class DemoUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": [
        {"tags": ["clean", "fast"], "notes": "good grasp"}]})

    tags: list[str] | None = Field(None, description="replaces the demo's tags")
    notes: str | None = Field(None, max_length=10_000)
    success: bool | None = Field(None, description="set or correct the success label (kept in "
                                                   "the demo's history)")
    rating: int | None = Field(None, ge=1, le=5, description="a 1-5 rating of the take "
                                                             "(kept in the demo's history)")


class TrimRequest(BaseModel):
    """Keep steps [start, stop) of a demo as a new demo (the original never changes)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={
        "examples": [{"start": 0, "stop": 170}]})

    start: int = Field(0, ge=0, le=1_000_000, description="first step kept (a cut head needs "
                                                          "recorded qpos/qvel)")
    stop: int = Field(..., ge=1, le=1_000_000, description="one past the last step kept")


class HistoryEntry(BaseModel):
    at: str
    who: str
    change: dict[str, Any] = Field(description="{field: [old, new]} for labels, or "
                                               "trimmed_to / trimmed_from with the steps")


class ImportResult(BaseModel):
    ids: list[int]
    task: str
    format: str


class DemoSummary(BaseModel):
    rows: list[dict[str, Any]] = Field(description="per task and source: demos, successes, unknown")
    total: int


def public(record: DemoRecord) -> DemoPublic:
    return DemoPublic(**record.to_dict())


def _filters(task, demonstrator, source, pso, success, tag, created_after, created_before,
             verdict=None):
    return {"task": task, "demonstrator": demonstrator, "source": source, "pso": pso,
            "success": success, "tag": tag, "created_after": created_after,
            "created_before": created_before, "verdict": verdict}


@router.get("/api/demos", response_model=DemoPage, operation_id="list_demos", dependencies=READ,
            summary="List demonstrations")
def list_demos(store: StoreDep, task: str | None = None, demonstrator: str | None = None,
               source: str | None = None, pso: bool | None = None, success: bool | None = None,
               tag: str | None = None,
               created_after: Annotated[str | None, Query(description="ISO date/time")] = None,
               created_before: Annotated[str | None, Query(description="ISO date/time")] = None,
               order_by: Annotated[str, Query(description=f"one of {', '.join(ORDER_COLUMNS)}")] = "id",
               descending: bool = False, limit: Annotated[int, Query(ge=1, le=1000)] = 100,
               offset: QueryCount = 0,
               verdict: Annotated[Literal["good", "trim", "re-record"] | None,
                                  Query(description="the quality report's verdict")] = None,
               ) -> DemoPage:
    """Filter by task, demonstrator, source, PSO, success, tag, creation date and quality
    verdict; sort and page."""
    if order_by not in ORDER_COLUMNS:
        raise invalid(["query", "order_by"], f"cannot order by {order_by!r}; expected one of "
                                             f"{', '.join(ORDER_COLUMNS)}")
    filters = _filters(task, demonstrator, source, pso, success, tag, created_after, created_before,
                       verdict)
    records = store.demos.list(limit=limit, offset=offset, order_by=order_by,
                               descending=descending, **filters)
    return DemoPage(demos=[public(r) for r in records], total=store.demos.count(**filters),
                    limit=limit, offset=offset)


@router.get("/api/demos/summary", response_model=DemoSummary, operation_id="demo_summary", dependencies=READ,
            summary="Demo counts per task and source")
def demo_summary(store: StoreDep) -> DemoSummary:
    rows = store.demos.summary()
    return DemoSummary(rows=rows, total=sum(r["demos"] for r in rows))


def download_response(data: bytes, fmt: str, stem: str) -> Response:
    return Response(data, media_type=MEDIA_TYPES[fmt], headers={
        "Content-Disposition": f'attachment; filename="{stem}.{EXTENSIONS[fmt]}"'})


@router.get("/api/demos/export", operation_id="export_demos", dependencies=FULL,
            summary="Download many demos as one file",
            responses={200: {"content": {"application/octet-stream": {}}}})
def export_demos_route(store: StoreDep, task: str, format: ExportFormat = "dapg",
                       ids: Annotated[str | None, Query(description="comma-separated ids")] = None,
                       demos: Annotated[str | None, Query(description="selector (instead of ids)")] = None,
                       dataset_id: DatasetId = None, video: LeRobotVideo = True) -> Response:
    """One DAPG pickle / NPZ / JSON / Minari dataset (zip) / LeRobot dataset (zip) with the
    selected demos of `task` (by `ids`, by selector, or all demos of the task)."""
    from backend.store.transfer import export_demos

    dataset_id = _dataset_id(dataset_id, format)

    selector = demos
    if ids:
        try:
            selector = "ids:" + ",".join(str(int(x)) for x in ids.split(",") if x.strip())
        except ValueError as exc:
            raise invalid(["query", "ids"], f"bad demo ids {ids!r}") from exc
    try:
        selected = store.demos.select(task, selector)
    except ValueError as exc:
        raise invalid(["query", "ids" if ids else "demos"], str(exc)) from exc
    if not selected:
        raise invalid(["query", "task"], f"no {task} demos selected")
    return download_response(export_demos(store, selected, format, dataset_id=dataset_id,
                                          video=video), format, f"{task}-demos")


def _dataset_id(dataset_id: str | None, fmt: str) -> str | None:
    from backend.store.formats import FormatError
    from backend.store.minari_format import check_dataset_id

    if dataset_id is None:
        return None
    if fmt != "minari":
        raise invalid(["query", "dataset_id"], "dataset_id names a Minari dataset: use it with "
                                               "format=minari")
    try:
        return check_dataset_id(dataset_id)
    except FormatError as exc:
        raise invalid(["query", "dataset_id"], str(exc)) from exc


@router.post("/api/demos/import", response_model=ImportResult, status_code=status.HTTP_201_CREATED,
             operation_id="import_demos", dependencies=READ, summary="Upload demos (all-or-nothing)")
async def import_demos_route(request: Request, store: StoreDep,
                             file: Annotated[UploadFile, File(description="DAPG pickle, NPZ or JSON")],
                             task: Annotated[str, Form()],
                             demonstrator: Annotated[str | None, Form()] = None,
                             format: Annotated[Format | None, Form()] = None,
                             tags: Annotated[str, Form(description="comma-separated")] = "",
                             ) -> ImportResult:
    """Multipart upload of a DAPG pickle (read with a restricted unpickler), NPZ or JSON.
    Every demo is validated before anything is stored; one bad demo and nothing is imported
    (422 naming the problem). Larger than the configured limit: 413."""
    from fastapi.concurrency import run_in_threadpool

    from backend.sim.tasks import task_names
    from backend.store.transfer import import_demos

    if task not in task_names():
        raise invalid(["body", "task"], f"unknown task {task!r}; expected one of {', '.join(task_names())}")
    limit = int(request.app.state.settings.max_upload_mb * 1024 * 1024)
    data = await file.read(limit + 1)
    if len(data) > limit:
        return Response(status_code=413, media_type="application/json",
                        content=f'{{"detail": "upload larger than {limit} bytes"}}')
    fmt = format or detect_format(file.filename, data)
    tag_list = [t.strip() for t in tags.split(",") if t.strip()]
    ids = await run_in_threadpool(import_demos, store, data, fmt, task,
                                  demonstrator=demonstrator, tags=tag_list)
    return ImportResult(ids=ids, task=task, format=fmt)


@router.get("/api/demos/{demo_id}", response_model=DemoPublic, operation_id="get_demo", dependencies=READ,
            summary="A demo's metadata")
def get_demo(demo_id: RowId, store: StoreDep) -> DemoPublic:
    return public(store.demos.get(demo_id))


@router.get("/api/demos/{demo_id}/download", operation_id="download_demo", dependencies=FULL,
            summary="Download one demo",
            responses={200: {"content": {"application/octet-stream": {}}}})
def download_demo(demo_id: RowId, store: StoreDep, format: ExportFormat = "dapg",
                  dataset_id: DatasetId = None, video: LeRobotVideo = True) -> Response:
    from backend.store.transfer import export_demos

    dataset_id = _dataset_id(dataset_id, format)
    record = store.demos.get(demo_id)
    return download_response(export_demos(store, [demo_id], format, dataset_id=dataset_id,
                                          video=video), format, f"{record.task}-demo-{demo_id}")


@router.get("/api/demos/{demo_id}/series", operation_id="demo_series", dependencies=READ,
            summary="Per-step series of a demo for plotting")
def demo_series(demo_id: RowId, store: StoreDep) -> dict[str, Any]:
    """Time series derived from the stored arrays: reward, goal achieved, PSO activity and, for
    relocate, object–target and palm–object distances (from the observation's relative
    vectors); for door the hinge angle."""
    record = store.demos.get(demo_id)
    traj = store.demos.load(demo_id)
    obs = traj.observations
    series: dict[str, Any] = {"step": list(range(traj.length)), "reward": traj.rewards.tolist()}
    if traj.goal_achieved is not None:
        series["goal_achieved"] = traj.goal_achieved.astype(int).tolist()
    if traj.pso_active is not None:
        series["pso_active"] = traj.pso_active.astype(int).tolist()
    from backend.sim.tasks import task_class  # MuJoCo: not at app import

    for name, values in task_class(record.task).demo_series(obs).items():
        series[name] = values.tolist()
    return {"id": demo_id, "task": record.task, "series": series}


@router.get("/api/demos/{demo_id}/video", operation_id="demo_video", dependencies=READ,
            summary="A video of the demo (WebM, rendered offscreen)",
            response_class=FileResponse,
            responses={200: {"content": {"video/webm": {}},
                             "description": "WebM (VP8) video; `X-Video-Source` says whether "
                                            "it shows the recorded states or a re-simulation"},
                       422: {"description": "bad camera, size or fps (named)"},
                       503: {"description": "this server cannot render (no OpenGL context)"}})
def demo_video(demo_id: RowId, store: StoreDep, request: Request,
               camera: Annotated[str | None, Query(
                   description="studio (the studio's default view, default) or a camera of "
                               "the task's MJCF: fixed, vil_camera (pen: view_1 ... view_5)")] = None,
               size: Annotated[str | None, Query(description=(
                   f"{', '.join(VIDEO_SIZES)} or DEXSTUDIO_VIDEO_SIZE (the default)"))] = None,
               fps: Annotated[float | None, Query(gt=0, le=100, description=(
                   "frames per second: 25, 50 or DEXSTUDIO_VIDEO_FPS (the default)"))] = None,
               ) -> FileResponse:
    """The demo drawn from its initial state and recorded joint positions, one frame every
    round(100 / fps) control steps, played in real time. A demo stored without joint
    positions (e.g. the DAPG human door pickle) is re-simulated from its recorded actions
    first (`X-Video-Source: replayed`). The first request renders (a few seconds for 200
    steps at 320×240 without a GPU); later ones read the cached file. Range requests work."""
    from backend.sim.render import RenderError, RenderOptionError, RenderOptions

    settings = request.app.state.settings
    record = store.demos.get(demo_id)  # 404 first
    # A few sizes and rates only: every combination is a render of seconds and a cached file.
    sizes = sorted({*VIDEO_SIZES, settings.video_size})
    rates = sorted({*VIDEO_FPS, settings.video_fps})
    if size is not None and size not in sizes:
        raise invalid(["query", "size"], f"size {size!r} is not offered; expected one of "
                                         f"{', '.join(sizes)}")
    if fps is not None and fps not in rates:
        raise invalid(["query", "fps"], f"fps {fps:g} is not offered; expected one of "
                                        f"{', '.join(f'{r:g}' for r in rates)}")
    try:
        options = RenderOptions.from_text(camera=camera or settings.video_camera,
                                          size=size or settings.video_size,
                                          fps=fps or settings.video_fps)
    except RenderOptionError as exc:  # only the server's own DEXSTUDIO_VIDEO_* can be bad here
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE,
                            f"the server's video settings are invalid: {exc}") from exc
    try:
        video = request.app.state.demo_videos.get(store, demo_id, options)
    except RenderOptionError as exc:  # a camera this task does not have
        raise invalid(["query", "camera"], str(exc)) from exc
    except RenderError as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE,
                            f"cannot render demo {demo_id}: {exc}") from exc
    info = video.info
    return FileResponse(video.path, media_type="video/webm",
                        filename=f"{record.task}-demo-{demo_id}.webm", content_disposition_type="inline",
                        headers={"X-Video-Source": info["source"], "X-Video-Frames": str(info["frames"]),
                                 "X-Video-Fps": f"{info['fps']:g}", "X-Video-Camera": info["camera"],
                                 "Cache-Control": "private, max-age=3600"})


@router.patch("/api/demos/{demo_id}", response_model=DemoPublic, operation_id="update_demo", dependencies=FULL,
              summary="Set tags, notes, success label or rating")
def update_demo(demo_id: RowId, body: DemoUpdate, store: StoreDep, request: Request) -> DemoPublic:
    """Tags and notes replace; a success label or rating is recorded in the history."""
    store.demos.update(demo_id, tags=body.tags, notes=body.notes)
    if body.success is not None or body.rating is not None:
        store.demos.label(demo_id, success=body.success, rating=body.rating,
                          who=getattr(request.state, "principal_name", ""))
    return public(store.demos.get(demo_id))


@router.post("/api/demos/{demo_id}/trim", response_model=DemoPublic, status_code=201,
             operation_id="trim_demo", dependencies=FULL, summary="Cut a demo's head or tail")
def trim_demo(demo_id: RowId, body: TrimRequest, store: StoreDep, request: Request) -> DemoPublic:
    """A new demo of steps [start, stop) whose `extra.trimmed_from` names the original; its
    initial state is the state at `start` (rebuilt from the recorded qpos/qvel). The stored
    trajectory is immutable: the original stays as it was, its history says where the cut
    went. 422 naming the bad step range."""
    try:
        new_id = store.demos.trim(demo_id, body.start, body.stop,
                                  who=getattr(request.state, "principal_name", ""))
    except DemoValidationError as exc:
        raise invalid(["body"], str(exc)) from exc
    return public(store.demos.get(new_id))


@router.get("/api/demos/{demo_id}/history", response_model=list[HistoryEntry],
            operation_id="demo_history", dependencies=READ, summary="A demo's label changes and trims")
def demo_history(demo_id: RowId, store: StoreDep) -> list[HistoryEntry]:
    return [HistoryEntry(**h) for h in store.demos.history(demo_id)]


@router.delete("/api/demos/{demo_id}", status_code=status.HTTP_204_NO_CONTENT,
               operation_id="delete_demo", dependencies=FULL, summary="Delete a demo")
def delete_demo(demo_id: RowId, store: StoreDep) -> Response:
    store.demos.delete(demo_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
