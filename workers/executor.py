"""Execution of one claimed run: config → task, demos, sampler → `train(...)`, with the
algorithm's progress/checkpoint callbacks adapted to the store.

The algorithms know nothing of the store; this module is where their callbacks become
fenced metric rows, checkpoints, artifacts and log lines, and where cancellation, lease loss
and worker shutdown turn into exceptions raised at the next iteration boundary.
"""

from __future__ import annotations

import io
import logging
import math
import threading
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

from backend.store import LeaseLost, RunRecord, Store

log = logging.getLogger(__name__)


class RunCancelled(Exception):
    """The user cancelled the run."""


class WorkerStopping(Exception):
    """The worker is shutting down; the run goes back to the queue."""


def serialise_state(state: dict[str, Any]) -> bytes:
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.getvalue()


def deserialise_state(data: bytes) -> dict[str, Any]:
    # weights_only: torch's restricted unpickler (tensors, containers, primitives only).
    return torch.load(io.BytesIO(data), weights_only=True)


def clean_metrics(metrics: dict[str, Any]) -> dict[str, Any]:
    """JSON-safe metrics: numpy scalars to Python, NaN/inf to None."""
    out: dict[str, Any] = {}
    for key, value in metrics.items():
        if hasattr(value, "item"):
            value = value.item()
        if isinstance(value, float) and not math.isfinite(value):
            value = None
        out[key] = value
    return out


@dataclass
class RunContext:
    """What a backend needs to execute a run."""

    store: Store
    run: RunRecord
    worker_id: str
    lease_seconds: float
    heartbeat_seconds: float
    sampler_threads: int
    stop_event: threading.Event
    video: dict[str, Any] = field(default_factory=dict)
    """Run video settings: episodes (0: none), camera, size, fps (Settings' run_video_episodes,
    video_camera, video_size, video_fps)."""


class StoreHooks:
    """progress/checkpoint callbacks that write into the store, plus a heartbeat thread."""

    def __init__(self, ctx: RunContext) -> None:
        self.ctx = ctx
        self.cancel_requested = threading.Event()
        self.lease_lost: LeaseLost | None = None
        self.best_success = -1.0
        self.best_iteration: int | None = None
        self._on_best: Callable[[int], None] | None = None
        self._heartbeat_stop = threading.Event()
        self._heartbeat = threading.Thread(target=self._beat, daemon=True,
                                           name=f"heartbeat-{ctx.run.id}")

    def __enter__(self) -> StoreHooks:
        self._heartbeat.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._heartbeat_stop.set()
        self._heartbeat.join(timeout=5)

    def _beat(self) -> None:
        ctx = self.ctx
        while not self._heartbeat_stop.wait(ctx.heartbeat_seconds):
            try:
                if ctx.store.runs.heartbeat(ctx.run.id, ctx.worker_id, ctx.lease_seconds):
                    self.cancel_requested.set()
            except LeaseLost as exc:
                self.lease_lost = exc
                return
            except Exception:  # a transient DB error must not kill the heartbeat
                log.exception("heartbeat of run %s failed; retrying", ctx.run.id)

    def check(self) -> None:
        """Raise if the run must stop now (called at every iteration boundary)."""
        if self.lease_lost is not None:
            raise self.lease_lost
        if self.cancel_requested.is_set():
            raise RunCancelled()
        if self.ctx.stop_event.is_set():
            raise WorkerStopping()

    def progress(self, metrics: dict[str, Any]) -> None:
        ctx = self.ctx
        record = clean_metrics(metrics)
        iteration = int(record["iteration"])
        if ctx.store.runs.add_metrics(ctx.run.id, ctx.worker_id, iteration, record,
                                      ctx.lease_seconds):
            self.cancel_requested.set()
        success = record.get("success_rate")
        if success is not None and success > self.best_success:
            self.best_success, self.best_iteration = success, iteration
            if self._on_best is not None:
                self._on_best(iteration)
        self.check()

    def checkpoint(self, state: dict[str, Any]) -> None:
        ctx = self.ctx
        iteration = int(state["iteration"])
        ctx.store.runs.save_checkpoint(ctx.run.id, ctx.worker_id, iteration,
                                       serialise_state(state), ctx.lease_seconds)
        self.check()

    def log(self, level: str, message: str) -> None:
        self.ctx.store.runs.log(self.ctx.run.id, level, message)


def execute_local(ctx: RunContext) -> str:
    """Run the training in this process; returns the final status."""
    from backend.learn.configs import make_config
    from backend.learn.training import run_training
    from backend.sim.sampler import ThreadedSampler
    from backend.sim.tasks import load

    store, run = ctx.store, ctx.run
    with StoreHooks(ctx) as hooks:
        try:
            cfg = make_config(run.algo, run.config)
            task = load(run.task, **run.task_overrides)
            demos = store.demos.load_many(run.demo_ids)
            resume_from = None
            if run.checkpoint_iteration >= 0:
                data, _, _ = store.runs.get_artifact(run.id, "checkpoint")
                resume_from = deserialise_state(data)
                hooks.log("info", f"resuming from checkpoint at iteration {run.checkpoint_iteration}")
            else:
                hooks.log("info", f"starting {run.algo} on {run.task} with {len(demos)} demos, "
                                  f"seed {run.seed}")
            publisher = ArtifactPublisher(ctx, task, demos)
            with ThreadedSampler(task, n_threads=ctx.sampler_threads) as sampler:
                def on_checkpoint(state: dict[str, Any]) -> None:
                    hooks.checkpoint(state)
                    publisher.on_checkpoint(state)

                result = run_training(run.algo, cfg, task, demos, sampler,
                                      progress=hooks.progress, checkpoint=on_checkpoint,
                                      resume_from=resume_from)
            publisher.on_finish(result)
            store.runs.finish(run.id, ctx.worker_id, "succeeded")
            hooks.log("info", f"finished: {result.final.get('success_rate')} success rate")
            return "succeeded"
        except RunCancelled:
            hooks.log("info", "cancelled by the user; metrics so far are kept")
            store.runs.finish(run.id, ctx.worker_id, "cancelled")
            return "cancelled"
        except WorkerStopping:
            store.runs.release(run.id, ctx.worker_id)
            return "released"
        except LeaseLost:
            log.warning("run %s: lease lost; another worker owns it now", run.id)
            return "lease_lost"
        except Exception as exc:
            detail = "".join(traceback.format_exception_only(type(exc), exc)).strip()
            log.exception("run %s failed", run.id)
            try:
                hooks.log("error", traceback.format_exc(limit=8))
                store.runs.finish(run.id, ctx.worker_id, "failed", error=detail)
            except LeaseLost:
                return "lease_lost"
            return "failed"


class ArtifactPublisher:
    """Turns checkpoints and results into downloadable artifacts: policies, reward maps."""

    def __init__(self, ctx: RunContext, task: Any, demos: list[Any]) -> None:
        from workers.artifacts import reference_for_maps

        self.ctx = ctx
        self.task = task
        self.reference = reference_for_maps(task, demos)

    def _put(self, kind: str, iteration: int, data: bytes, meta: dict[str, Any], *,
             replace_kind: bool = False) -> None:
        self.ctx.store.runs.put_artifact(self.ctx.run.id, self.ctx.worker_id, kind, iteration,
                                         data, meta, self.ctx.lease_seconds,
                                         replace_kind=replace_kind)

    def on_checkpoint(self, state: dict[str, Any]) -> None:
        from workers.artifacts import policy_artifact, reward_map_artifact

        iteration = int(state["iteration"])
        self._put("policy_latest", iteration, *policy_artifact(state, self.task),
                  replace_kind=True)
        reward_map = reward_map_artifact(state, self.task, self.reference)
        if reward_map is not None:
            self._put("reward_map", iteration, *reward_map)

    def on_finish(self, result: Any) -> None:
        from workers.artifacts import best_policy_artifact, policy_artifact

        iteration = int(result.state["iteration"])
        self._put("policy_final", iteration, *policy_artifact(result.state, self.task),
                  replace_kind=True)
        best = best_policy_artifact(result, self.task)
        if best is not None:
            self._put("policy_best", best[0], best[1], best[2], replace_kind=True)
        self._put_video(result.state, iteration)

    def _put_video(self, state: dict[str, Any], iteration: int) -> None:
        """The final policy's evaluation video. Never fails the run: an error is stored in
        its place (the run page shows why there is no video) and logged."""
        from workers.artifacts import evaluation_video_artifact

        settings = self.ctx.video
        if not settings.get("episodes"):
            return
        try:
            data, meta = evaluation_video_artifact(state, self.task, **settings,
                                                   sampler_threads=self.ctx.sampler_threads)
        except LeaseLost:
            raise
        except Exception as exc:
            reason = "".join(traceback.format_exception_only(type(exc), exc)).strip()
            log.warning("run %s: no evaluation video: %s", self.ctx.run.id, reason)
            self.ctx.store.runs.log(self.ctx.run.id, "warning",
                                    f"evaluation video not rendered: {reason}")
            data, meta = b"", {"error": reason}
        self._put("video", iteration, data, meta, replace_kind=True)
