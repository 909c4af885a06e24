"""A finished run in a test database, trained by a real worker (fixtures that need a policy)."""

from __future__ import annotations

from backend.core.config import Settings
from backend.store import Store


def finished_bc_run(store: Store, settings: Settings, *, demos: str, epochs: int = 1,
                    owner: str = "t-researcher") -> int:
    """Queue a tiny BC run on door `demos` (a selector) and run it to the end in-process with
    a real Worker; returns its id."""
    from backend.api.routes.runs import build_specs
    from backend.api.schemas import RunCreate
    from workers.worker import Worker

    body = RunCreate(preset="BC", task="door", config={"epochs": epochs, "eval_episodes": 1},
                     demos=demos)
    (run_id,) = store.runs.create_many(build_specs(body, store, owner=owner))
    worker = Worker(settings)
    assert worker.run_once() == "succeeded", store.runs.get(run_id).error
    worker.store.close()
    return run_id
