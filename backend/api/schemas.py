"""Pydantic request/response models of the REST API (Create / Update / Public split)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

RunStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class RunCreate(BaseModel):
    """Launch one run per seed of one configuration (they share a group)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"preset": "DAPG", "task": "door", "demos": "all", "seeds": [0, 1],
         "config": {"iterations": 40}},
        {"algo": "airl", "task": "relocate", "demos": "source:policy",
         "config": {"state_masking": True, "iterations": 100}, "seeds": [0]},
    ]})

    algo: str | None = Field(None, description="bc, npg, dapg, airl or gail (or give a preset)")
    preset: str | None = Field(None, description="named set-up from GET /api/algorithms, e.g. 'AIRL + masking'")
    task: str = Field(..., description="relocate, door, hammer or pen")
    config: dict[str, Any] = Field(default_factory=dict,
                                   description="overrides of the algorithm's config fields")
    task_overrides: dict[str, Any] = Field(default_factory=dict,
                                           description="overrides of the task's MDP settings (e.g. horizon)")
    demos: str | None = Field("all", description="demo selector: all, ids:1,2, tag:NAME, source:NAME, "
                                                  "demonstrator:NAME, success (join with +)")
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1, max_length=32,
                             description="one run per seed")
    name: str = Field("", max_length=200, description="free-text label")
    backend: Literal["any", "local", "ray"] = Field("any", description="which workers may run it")


class RunPublic(BaseModel):
    id: int
    name: str
    algo: str
    task: str
    preset: str | None
    group_id: str
    seed: int
    status: RunStatus
    config: dict[str, Any]
    task_overrides: dict[str, Any]
    demo_selector: str | None
    demo_ids: list[int]
    backend: str
    owner: str
    worker_id: str | None
    attempts: int
    cancel_requested: bool
    iterations: int
    iteration: int = Field(description="last completed iteration (-1: none)")
    progress: float = Field(description="fraction of iterations done")
    checkpoint_iteration: int
    best_success: float | None
    last_success: float | None
    reward_maps: bool = Field(description="whether the run writes reward maps "
                                          "(GET /api/runs/{id}/reward-map): AIRL on relocate")
    error: str | None
    created_at: str
    started_at: str | None
    finished_at: str | None
    updated_at: str | None


class RunLaunched(BaseModel):
    group_id: str
    runs: list[RunPublic]


class RunList(BaseModel):
    runs: list[RunPublic]
    count: int


class AlgorithmInfo(BaseModel):
    algo: str
    description: str
    config_schema: dict[str, Any] = Field(description="JSON schema: type, default, description, "
                                                      "minimum/maximum or enum per field")
    needs_demos: bool


class PresetInfo(BaseModel):
    name: str
    algo: str
    overrides: dict[str, Any]


class AlgorithmCatalogue(BaseModel):
    algorithms: list[AlgorithmInfo]
    presets: list[PresetInfo]
    tasks: list[str]


class LogLine(BaseModel):
    id: int
    ts: float
    level: str
    message: str
