"""Datasets: named, versioned, immutable demo sets (backend/store/datasets.py). Create a
version from a selector, list and read them, download their demos; runs and experiments cite
one as `"demos": "dataset:NAME@VERSION"` (a name without a version is pinned to its latest
when the run is launched)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Query, Request, Response, status
from pydantic import BaseModel, ConfigDict, Field

from backend.api.auth import require
from backend.api.deps import StoreDep
from backend.api.errors import invalid
from backend.api.routes.demos import ExportFormat, LeRobotVideo, download_response
from backend.api.strict import strict_router
from backend.store import DatasetRecord
from backend.store.demos import DemoValidationError

router = strict_router(tags=["datasets"], dependencies=[Depends(require("researcher"))])


class DatasetCreate(BaseModel):
    """Freeze the demos a selector chooses now as the next version of `name`."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={
        "examples": [{"name": "relocate-recordings", "task": "relocate",
                      "demos": "tag:recordings-seed7+success",
                      "description": "the successful takes of demonstrator 7"}]})

    name: str = Field(..., description="1-64 letters, digits, _ . -")
    task: str = Field(..., description="relocate, door, hammer or pen")
    demos: str = Field("all", max_length=10_000,
                       description="demo selector: ids:1,2 | tag:NAME | source:NAME | success | "
                                   "dataset:NAME@V, joined with +")
    description: str = Field("", max_length=10_000)


class DatasetPublic(BaseModel):
    id: int
    name: str
    version: int
    reference: str = Field(description="NAME@VERSION: train on it with "
                                       "\"demos\": \"dataset:NAME@VERSION\"")
    task: str
    demo_ids: list[int]
    demos: int
    content_hash: str = Field(description="sha256 over the demos' ids, array digests and "
                                          "training metadata: equal hashes, equal data")
    selector: str = Field(description="the selector that chose the demos")
    description: str
    owner: str
    created_at: str


def public(record: DatasetRecord) -> DatasetPublic:
    return DatasetPublic(**record.to_dict())


@router.post("/api/datasets", response_model=DatasetPublic, status_code=status.HTTP_201_CREATED,
             operation_id="create_dataset", summary="Create a dataset version from a selector")
def create_dataset(body: DatasetCreate, store: StoreDep, request: Request) -> DatasetPublic:
    """The next version of `name` (1 if new) holding exactly the `task` demos `demos`
    selects now; versions never change, and a demo a dataset holds cannot be deleted."""
    from backend.sim.tasks import task_names

    if body.task not in task_names():
        raise invalid(["body", "task"], f"unknown task {body.task!r}; expected one of "
                                        f"{', '.join(task_names())}")
    try:
        record = store.datasets.create(body.name, body.task, body.demos,
                                       description=body.description,
                                       owner=getattr(request.state, "principal_name", ""))
    except DemoValidationError as exc:
        field = "name" if "dataset name" in str(exc) else "demos"
        raise invalid(["body", field], str(exc)) from exc
    return public(record)


@router.get("/api/datasets", response_model=list[DatasetPublic], operation_id="list_datasets",
            summary="Every version of every dataset")
def list_datasets(store: StoreDep, task: str | None = None,
                  name: Annotated[str | None, Query(max_length=64)] = None
                  ) -> list[DatasetPublic]:
    return [public(r) for r in store.datasets.list(task=task, name=name)]


@router.get("/api/datasets/{name}", response_model=DatasetPublic,
            operation_id="get_latest_dataset", summary="A dataset's latest version")
def get_latest_dataset(name: str, store: StoreDep) -> DatasetPublic:
    return public(store.datasets.get(name))


@router.get("/api/datasets/{name}/{version}", response_model=DatasetPublic,
            operation_id="get_dataset", summary="One version of a dataset")
def get_dataset(name: str, version: Annotated[int, Path(ge=1, le=10**9)], store: StoreDep
                ) -> DatasetPublic:
    return public(store.datasets.get(name, version))


@router.get("/api/datasets/{name}/{version}/download", operation_id="download_dataset",
            summary="A dataset version's demos as one file",
            responses={200: {"content": {"application/octet-stream": {}}}})
def download_dataset(name: str, version: Annotated[int, Path(ge=1, le=10**9)],
                     store: StoreDep, format: ExportFormat = "npz",
                     video: LeRobotVideo = True) -> Response:
    """DAPG pickle, NPZ, JSON or LeRobot dataset (zip) of exactly the version's demos
    (Minari: GET /api/demos/export?demos=dataset:NAME@VERSION&format=minari)."""
    from backend.store.transfer import export_demos

    record = store.datasets.get(name, version)
    if format == "minari":
        raise invalid(["query", "format"], "minari: use GET /api/demos/export?demos="
                                           f"dataset:{record.reference}&format=minari")
    return download_response(export_demos(store, record.demo_ids, format, video=video), format,
                     f"{record.task}-dataset-{record.name}-v{record.version}")
