"""Trained policies: the final and best policy of every finished run, downloadable as a torch
state dict or as a portable mean-action model (ONNX, torch.export, TorchScript)."""

from __future__ import annotations

from typing import Literal

from fastapi import Depends, Response
from pydantic import BaseModel, Field

from backend.api.auth import require
from backend.api.deps import RowId, StoreDep
from backend.api.routes.runs import PolicyFormat, PolicyWhich, policy_download
from backend.api.strict import strict_router
from backend.store import NotFound

router = strict_router(tags=["policies"], dependencies=[Depends(require("researcher"))])


class PolicyPublic(BaseModel):
    run_id: int
    which: Literal["final", "best"]
    algo: str
    task: str
    seed: int
    group_id: str
    iteration: int = Field(description="training iteration the policy comes from")
    success_rate: float | None = Field(description="evaluation success at that iteration")
    obs_dim: int | None
    act_dim: int | None
    download: str = Field(description="relative URL of the state-dict download")


@router.get("/api/policies", response_model=list[PolicyPublic], operation_id="list_policies",
            summary="Final and best policies of finished runs")
def list_policies(store: StoreDep, task: str | None = None) -> list[PolicyPublic]:
    out = []
    for run in store.runs.list(status="succeeded", task=task, limit=1000):
        for which, kind in (("final", "policy_final"), ("best", "policy_best")):
            try:
                _, meta, iteration = store.runs.get_artifact(run.id, kind)
            except NotFound:  # a run without that artifact is simply not listed
                continue
            out.append(PolicyPublic(
                run_id=run.id, which=which, algo=run.algo, task=run.task, seed=run.seed,
                group_id=run.group_id, iteration=iteration, success_rate=meta.get("success_rate"),
                obs_dim=meta.get("obs_dim"), act_dim=meta.get("act_dim"),
                download=f"/api/policies/{run.id}/download?which={which}"))
    return out


@router.get("/api/policies/{run_id}/download", operation_id="download_policy",
            summary="Download a run's policy",
            responses={200: {"content": {"application/octet-stream": {}}}})
def download(run_id: RowId, store: StoreDep, format: PolicyFormat = "state_dict",
             which: PolicyWhich = "final") -> Response:
    """Same files as GET /api/runs/{run_id}/policy: the policy file (`state_dict`) or its mean
    action as `onnx`, `torch_export` or `torchscript`."""
    return policy_download(store, run_id, format, which)
