"""Scale-out on Ray: run execution on a Ray cluster (`RayJobBackend`, `dexstudio worker
--backend ray --ray-address ADDR`); rollout sampling on Ray actors is a sampler like the others
(`backend.sim.ray_sampler.RaySampler`).

The SQLite database stays the record and only the worker process (the Ray driver) touches
it: the training runs as a Ray task on the cluster and streams its metrics, checkpoints and
result back through a small channel actor; the driver writes them with the same fenced store
calls as a local run, and forwards cancellation and shutdown to the task. Ray is an optional
dependency (`pip install "dexstudio[ray]"`).

Ray 2.x enables token authentication by default: start the cluster and the worker with the
same `RAY_AUTH_MODE` (and token). Tests use their own head on 127.0.0.1 and stop it.
"""

from __future__ import annotations

import logging
import types
from typing import Any

from backend.core.trajectory import Trajectory
from backend.sim.ray_sampler import ensure_ray, task_from_config
from backend.sim.sampler import ThreadedSampler
from backend.sim.tasks import TaskConfig
from backend.store import LeaseLost
from workers.executor import (
    ArtifactPublisher,
    RunCancelled,
    RunContext,
    StoreHooks,
    WorkerStopping,
    deserialise_state,
    serialise_state,
)
from workers.worker import JobBackend

log = logging.getLogger(__name__)


# ============================================================================ run execution
class _Channel:
    """Messages from a remote training task to its driver, and stop requests back."""

    def __init__(self) -> None:
        self.messages: list[tuple[str, Any]] = []
        self.stop: str | None = None

    def put(self, kind: str, payload: Any) -> str | None:
        self.messages.append((kind, payload))
        return self.stop

    def drain(self) -> list[tuple[str, Any]]:
        out, self.messages = self.messages, []
        return out

    def request_stop(self, reason: str) -> None:
        self.stop = reason


class _StopRequested(Exception):
    pass


def _train_remote(run: dict[str, Any], task_config: TaskConfig, demos: list[Trajectory],
                  resume: bytes | None, channel: Any, sampler_threads: int) -> str:
    """The training, on a Ray worker: metrics/checkpoints go to `channel`."""
    import ray

    from backend.learn.configs import make_config
    from backend.learn.training import run_training
    cfg = make_config(run["algo"], run["config"])
    task = task_from_config(task_config)

    def send(kind: str, payload: Any) -> None:
        # Blocking put: keeps the order and gives the driver back-pressure.
        if ray.get(channel.put.remote(kind, payload)) is not None:
            raise _StopRequested()

    with ThreadedSampler(task, n_threads=sampler_threads) as sampler:
        try:
            result = run_training(
                run["algo"], cfg, task, demos, sampler,
                progress=lambda metrics: send("metric", metrics),
                checkpoint=lambda state: send("checkpoint", serialise_state(state)),
                resume_from=None if resume is None else deserialise_state(resume))
        except _StopRequested:
            return "stopped"
    send("result", serialise_state({"state": result.state, "best": result.best,
                                    "final": result.final}))
    return "done"


class RayJobBackend(JobBackend):
    """Execute claimed runs as Ray tasks on a cluster; the driver keeps the store current."""

    name = "ray"

    def __init__(self, address: str | None = None, poll_seconds: float = 0.2) -> None:
        self.address = address
        self.poll_seconds = poll_seconds
        self.ray = ensure_ray(address)
        self._channel_cls = self.ray.remote(num_cpus=0)(_Channel)
        self._train = self.ray.remote(_train_remote)

    def execute(self, ctx: RunContext) -> str:
        from backend.sim.tasks import load

        ray, store, run = self.ray, ctx.store, ctx.run
        task = load(run.task, **run.task_overrides)
        demos = store.demos.load_many(run.demo_ids)
        resume = None
        if run.checkpoint_iteration >= 0:
            resume, _, _ = store.runs.get_artifact(run.id, "checkpoint")
        channel = self._channel_cls.remote()
        with StoreHooks(ctx) as hooks:
            hooks.log("info", f"executing on Ray ({self.address or 'local cluster'}); "
                              f"{'resuming from iteration ' + str(run.checkpoint_iteration) if resume else 'starting'}")
            publisher = ArtifactPublisher(ctx, task, demos)
            future = self._train.options(num_cpus=ctx.sampler_threads).remote(
                {"algo": run.algo, "config": run.config}, task.config, demos, resume, channel,
                ctx.sampler_threads)
            outcome: str | None = None
            try:
                while True:
                    done, _ = ray.wait([future], timeout=self.poll_seconds)
                    for kind, payload in ray.get(channel.drain.remote()):
                        if kind == "metric":
                            hooks.progress(payload)
                        elif kind == "checkpoint":
                            state = deserialise_state(payload)
                            hooks.checkpoint(state)
                            publisher.on_checkpoint(state)
                        elif kind == "result":
                            body = deserialise_state(payload)
                            publisher.on_finish(types.SimpleNamespace(**body))
                            outcome = "succeeded"
                    hooks.check()
                    if done:
                        ray.get(future)  # re-raise a remote failure
                        break
            except RunCancelled:
                channel.request_stop.remote("cancel")
                ray.get(future)
                hooks.log("info", "cancelled by the user; metrics so far are kept")
                store.runs.finish(run.id, ctx.worker_id, "cancelled")
                return "cancelled"
            except WorkerStopping:
                channel.request_stop.remote("shutdown")
                ray.get(future)
                store.runs.release(run.id, ctx.worker_id)
                return "released"
            except LeaseLost:
                log.warning("run %s: lease lost; stopping its Ray task", run.id)
                ray.cancel(future, force=True)
                return "lease_lost"
            except Exception as exc:  # remote errors arrive as RayTaskError
                log.exception("run %s failed on Ray", run.id)
                ray.cancel(future, force=True)
                hooks.log("error", f"{type(exc).__name__}: {exc}"[:5000])
                store.runs.finish(run.id, ctx.worker_id, "failed",
                                  error=f"{type(exc).__name__}: {str(exc).splitlines()[0][:500]}")
                return "failed"
            finally:
                ray.kill(channel)
            if outcome is None:
                store.runs.finish(run.id, ctx.worker_id, "failed", error="remote task ended without a result")
                return "failed"
            store.runs.finish(run.id, ctx.worker_id, "succeeded")
            hooks.log("info", "finished on Ray")
            return outcome

    def close(self) -> None:
        if self.ray.is_initialized():
            self.ray.shutdown()
