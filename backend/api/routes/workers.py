"""The local worker processes this server supervises (`dexstudio serve --workers N`): whether
each is running, restarting after a crash, or failing at every start (and why)."""

from __future__ import annotations

from typing import Literal

from fastapi import Depends, Request
from pydantic import BaseModel, Field

from backend.api.auth import require
from backend.api.strict import strict_router

router = strict_router(tags=["workers"], dependencies=[Depends(require("researcher"))])


class WorkerStatus(BaseModel):
    index: int = Field(description="position in the pool (0 … workers−1)")
    pid: int | None = Field(description="process id while running")
    state: Literal["running", "restarting", "failing"] = Field(
        description="`failing`: it exited soon after each of its last two or more starts")
    restarts: int
    consecutive_failures: int = Field(description="quick exits in a row (restarts back off)")
    last_exit_code: int | None
    last_error: list[str] = Field(description="the last lines its last exited process wrote "
                                              "to stderr")
    next_start_in_s: float | None = Field(description="seconds until its next start, if exited")
    uptime_s: float | None


class WorkerPoolStatus(BaseModel):
    supervised: bool = Field(description="false when this server starts no local workers "
                                         "(workers run elsewhere on the same database)")
    workers: list[WorkerStatus]


@router.get("/api/workers", response_model=WorkerPoolStatus, operation_id="list_workers",
            summary="Local worker processes and their health")
def list_workers(request: Request) -> WorkerPoolStatus:
    pool = getattr(request.app.state, "worker_pool", None)
    if pool is None:
        return WorkerPoolStatus(supervised=False, workers=[])
    return WorkerPoolStatus(supervised=True,
                            workers=[WorkerStatus(**row) for row in pool.status()])
