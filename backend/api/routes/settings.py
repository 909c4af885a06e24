"""The JSON schemas of the settings the pages build their forms from: a task's MDP settings
(the Runs page's task settings, with each task's defaults) and the PSO settings (the studio's
swarm inputs), served from the settings classes themselves so that no page repeats a field
name, type or range. The algorithms' config schemas come with `GET /api/algorithms`."""

from __future__ import annotations

from typing import Any

from fastapi import Depends
from pydantic import BaseModel, Field

from backend.api.auth import require
from backend.api.strict import strict_router

router = strict_router(tags=["settings"], dependencies=[Depends(require("demonstrator"))])


class SettingsSchemas(BaseModel):
    task: dict[str, Any] = Field(description="JSON schema of TaskConfig (`task_overrides` of a "
                                             "run): type, default, description, minimum/maximum "
                                             "or enum per field")
    task_defaults: dict[str, dict[str, Any]] = Field(
        description="each task's own default settings (pen: horizon 100, success_steps 20)")
    pso: dict[str, Any] = Field(description="JSON schema of PSOConfig (a studio session's `pso` "
                                            "overrides), the bounds a session accepts")
    session: dict[str, Any] = Field(description="JSON schema of a studio session's settings "
                                                "(its task, input source and control mode "
                                                "choices, seed and rate bounds)")


@router.get("/api/settings", response_model=SettingsSchemas, operation_id="settings_schemas",
            summary="JSON schemas of the task, PSO and studio session settings")
def settings_schemas() -> SettingsSchemas:
    """What the Runs page's task settings and the studio's session controls are built from."""
    from backend.retarget.pso import PSOConfig  # MuJoCo: not at app import
    from backend.sim.tasks import TaskConfig, default_config, task_names
    from backend.studio.settings import SessionSettings

    return SettingsSchemas(task=TaskConfig.json_schema(),
                           task_defaults={name: default_config(name).to_dict()
                                          for name in task_names()},
                           pso=PSOConfig.json_schema(), session=SessionSettings.json_schema())
