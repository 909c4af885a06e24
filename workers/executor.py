"""Execution of one claimed run, one core for every backend: config → task, demos, the
checkpoint to resume from → the backend's training, with the algorithm's progress/checkpoint
callbacks adapted to the store.

The algorithms know nothing of the store; `execute_run` is where their metrics, checkpoints
(`TrainingState`, serialised once) and final state become fenced metric rows, checkpoint,
policy and reward artifacts and log lines, where a fixed-reward run gets the frozen learned
reward of its source run (copied into its own artifacts at its first start), and where cancellation, lease loss, worker shutdown and
failures become the run's final status. The local backend (`execute_local`) trains in this
process; the Ray backend (workers/ray_backend.py) trains on a cluster and feeds the same core.
"""

from __future__ import annotations

import logging
import math
import os
import socket
import threading
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from backend.learn.fixed_reward import REWARD_ALGOS, FrozenReward
from backend.learn.state import TrainingState
from backend.store import LeaseLost, NotFound, RunRecord, RunSpec, Store

log = logging.getLogger(__name__)


class RunCancelled(Exception):
    """The user cancelled the run."""


class WorkerStopping(Exception):
    """The worker is shutting down; the run goes back to the queue."""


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

    def checkpoint(self, iteration: int, data: bytes) -> None:
        ctx = self.ctx
        ctx.store.runs.save_checkpoint(ctx.run.id, ctx.worker_id, iteration, data,
                                       ctx.lease_seconds)
        self.check()

    def log(self, level: str, message: str) -> None:
        self.ctx.store.runs.log(self.ctx.run.id, level, message)


class RunExecution:
    """The store side of executing one claimed run, the same for every backend.

    `execute_run(ctx, train)` loads what the run needs (task, demos, the checkpoint to resume
    from), calls the backend's `train(execution)` — which trains here or elsewhere and feeds
    `metric`, `checkpoint` and `finish` as results come in — and turns how the training ended
    into the run's final status. A backend that trains elsewhere passes `stop` (ask the remote
    training to stop at its next iteration boundary and wait for it) and `abort` (kill it).
    """

    def __init__(self, ctx: RunContext, hooks: StoreHooks) -> None:
        from backend.sim.tasks import load

        run = ctx.run
        self.ctx, self.hooks = ctx, hooks
        self.task = load(run.task, **run.task_overrides)
        self.demos = ctx.store.demos.load_many(run.demo_ids)
        self.resume: bytes | None = None
        if run.checkpoint_iteration >= 0:
            self.resume, _, _ = ctx.store.runs.get_artifact(run.id, "checkpoint")
        self.publisher = ArtifactPublisher(ctx, self.task, self.demos)
        self.frozen_reward = None if run.reward_of is None else self._frozen_reward(run)
        self.final: TrainingState | None = None

    def _frozen_reward(self, run: RunRecord) -> FrozenReward:
        """The learned reward a fixed-reward run trains on. The first start copies it from
        the source run (its reward at the requested iteration, or its last) into this run's
        own `fixed_reward` artifact: a resume then uses the same reward even after the
        source was deleted, and the run record says what the reward is."""
        store, ctx = self.ctx.store, self.ctx
        if store.runs.artifact_iterations(run.id, "fixed_reward"):
            data, _, _ = store.runs.get_artifact(run.id, "fixed_reward")
            return FrozenReward.from_bytes(data)
        source_id = int(run.reward_of["run_id"])
        requested = run.reward_of.get("iteration")
        try:
            source = store.runs.get(source_id)
            if requested is None and source.status != "succeeded":
                raise ValueError(f"the reward's source run {source_id} {source.status} "
                                 f"({source.error or 'no error recorded'}): it has no final "
                                 "learned reward to train on")
            kind, data, _ = store.runs.reward_source(source_id, requested)
        except NotFound as exc:
            raise ValueError(f"no learned reward to train on: {exc}") from exc
        reward = FrozenReward.load(kind, data)
        info = {"run_id": source_id, "requested_iteration": requested, **reward.summary(),
                "source_name": source.name, "source_preset": source.preset,
                "source_variant": source.variant}
        self.publisher.put("fixed_reward", reward.iteration, reward.to_bytes(), info)
        store.runs.set_reward_of(run.id, ctx.worker_id, info, ctx.lease_seconds)
        self.hooks.log("info", f"training on the frozen reward of run {source_id}: "
                               f"{info['reward']}")
        return reward

    def metric(self, metrics: dict[str, Any]) -> None:
        self.hooks.progress(metrics)

    def checkpoint(self, state: TrainingState, data: bytes | None = None) -> None:
        """Store a checkpoint (`data`: its bytes when they came over the wire already, so a
        state is serialised once) and publish its artifacts."""
        self.publisher.before_checkpoint(state)
        self.hooks.checkpoint(state.iteration, state.to_bytes() if data is None else data)
        self.publisher.on_checkpoint(state)

    def finish(self, state: TrainingState) -> None:
        """The training's final state: final and best policies."""
        self.publisher.on_finish(state)
        self.final = state

    def check(self) -> None:
        self.hooks.check()


def _describe(exc: BaseException) -> str:
    """One line for the run's error field: the original exception (a remote one unwrapped)."""
    cause = getattr(exc, "cause", None)  # Ray's RayTaskError carries the task's exception
    original = cause if isinstance(cause, BaseException) else exc
    lines = "".join(traceback.format_exception_only(type(original), original)).strip()
    return lines.splitlines()[0][:500] if lines else type(original).__name__


def execute_run(ctx: RunContext, train: Callable[[RunExecution], None], *, where: str = "",
                stop: Callable[[str], None] | None = None,
                abort: Callable[[], None] | None = None) -> str:
    """Execute one run with a backend's `train`; returns the outcome (the run's final status,
    or "released" / "lease_lost")."""
    store, run = ctx.store, ctx.run
    with StoreHooks(ctx) as hooks:
        try:
            execution = RunExecution(ctx, hooks)
            if execution.resume is not None:
                hooks.log("info", f"resuming from checkpoint at iteration "
                                  f"{run.checkpoint_iteration}{where}")
            else:
                hooks.log("info", f"starting {run.algo} on {run.task} with "
                                  f"{len(execution.demos)} demos, seed {run.seed}{where}")
            train(execution)
            if execution.final is None:
                raise RuntimeError("the training ended without a result")
            store.runs.finish(run.id, ctx.worker_id, "succeeded")
            hooks.log("info", f"finished: {execution.final.last_success_rate} success rate")
            return "succeeded"
        except RunCancelled:
            if stop is not None:
                stop("cancel")
            hooks.log("info", "cancelled by the user; metrics so far are kept")
            store.runs.finish(run.id, ctx.worker_id, "cancelled")
            return "cancelled"
        except WorkerStopping:
            if stop is not None:
                stop("shutdown")
            store.runs.release(run.id, ctx.worker_id)
            return "released"
        except LeaseLost:
            log.warning("run %s: lease lost; another worker owns it now", run.id)
            if abort is not None:
                abort()
            return "lease_lost"
        except Exception as exc:
            log.exception("run %s failed", run.id)
            if abort is not None:
                abort()
            try:
                hooks.log("error", traceback.format_exc(limit=8)[-5000:])
                store.runs.finish(run.id, ctx.worker_id, "failed", error=_describe(exc))
            except LeaseLost:
                return "lease_lost"
            return "failed"


def execute_local(ctx: RunContext) -> str:
    """Run the training in this process; returns the outcome."""
    from backend.learn.configs import make_config
    from backend.learn.training import run_training
    from backend.sim.sampler import ThreadedSampler

    def train(execution: RunExecution) -> None:
        run = ctx.run
        cfg = make_config(run.algo, run.config)
        resume = None if execution.resume is None else TrainingState.from_bytes(execution.resume)
        with ThreadedSampler(execution.task, n_threads=ctx.sampler_threads) as sampler:
            result = run_training(run.algo, cfg, execution.task, execution.demos, sampler,
                                  progress=execution.metric, checkpoint=execution.checkpoint,
                                  resume_from=resume, frozen_reward=execution.frozen_reward)
        execution.finish(result.state)

    return execute_run(ctx, train)


class ForegroundRecord:
    """The store record of a run trained in the foreground (`dexstudio train`): created
    running and held by this process, with the same metrics, checkpoints, policy artifacts,
    heartbeat and final status as a worker's run, so the dashboard shows it like any other.
    `metric` raises RunCancelled when someone cancels the run on the dashboard."""

    def __init__(self, store: Store, spec: RunSpec, task: Any, demos: list[Any], *,
                 lease_seconds: float = 60.0, heartbeat_seconds: float = 10.0,
                 close_store: bool = False) -> None:
        self._close_store = close_store
        holder = f"cli-{socket.gethostname()}-{os.getpid()}"
        run_id = store.runs.create_recorded(spec, holder, lease_seconds)
        self.ctx = RunContext(store=store, run=store.runs.get(run_id), worker_id=holder,
                              lease_seconds=lease_seconds, heartbeat_seconds=heartbeat_seconds,
                              sampler_threads=0, stop_event=threading.Event())
        self.id = run_id
        self.hooks = StoreHooks(self.ctx).__enter__()
        self.publisher = ArtifactPublisher(self.ctx, task, demos)

    def backfill(self, history: list[dict[str, Any]]) -> None:
        """A resumed run's iterations before its checkpoint."""
        for record in history:
            self.hooks.progress(record)

    def metric(self, metrics: dict[str, Any]) -> None:
        self.hooks.progress(metrics)

    def checkpoint(self, state: TrainingState, data: bytes) -> None:
        self.publisher.before_checkpoint(state)
        self.hooks.checkpoint(state.iteration, data)
        self.publisher.on_checkpoint(state)

    def end(self, status: str, state: TrainingState | None = None,
            error: str | None = None) -> None:
        try:
            if state is not None:
                self.publisher.on_finish(state)
            self.ctx.store.runs.finish(self.id, self.ctx.worker_id, status, error=error)
        finally:
            self.hooks.__exit__(None, None, None)
            if self._close_store:
                self.ctx.store.close()


class ArtifactPublisher:
    """Turns checkpoints and results into downloadable artifacts: policies, reward maps."""

    def __init__(self, ctx: RunContext, task: Any, demos: list[Any]) -> None:
        from workers.artifacts import reference_for_maps

        self.ctx = ctx
        self.task = task
        self.demos = demos
        self.reference = reference_for_maps(task, demos)

    def put(self, kind: str, iteration: int, data: bytes, meta: dict[str, Any], *,
             replace_kind: bool = False) -> None:
        self.ctx.store.runs.put_artifact(self.ctx.run.id, self.ctx.worker_id, kind, iteration,
                                         data, meta, self.ctx.lease_seconds,
                                         replace_kind=replace_kind)

    def before_checkpoint(self, state: TrainingState) -> None:
        """The learned reward at every checkpoint (only the latest checkpoint is kept), so a
        fixed-reward run can start from any of them — written before the checkpoint: once
        the checkpoint is stored a crash resumes after it, and a reward written after it
        would be lost for good while a fixed-reward run may be waiting for it."""
        if state.algo in REWARD_ALGOS and state.parts.get("reward_model"):
            self.put("reward_model", state.iteration,
                      FrozenReward.from_state(state).to_bytes(), {"iteration": state.iteration})

    def on_checkpoint(self, state: TrainingState) -> None:
        from backend.learn.training import state_reward_from_state
        from workers.artifacts import demo_reward_artifact, policy_artifact, reward_map_artifact

        self.put("policy_latest", state.iteration, *policy_artifact(state, self.task),
                  replace_kind=True)
        fn = state_reward_from_state(state, self.task)  # built once for both pictures
        if fn is None:
            return
        reward_map = reward_map_artifact(state, self.task, self.reference, fn)
        if reward_map is not None:
            self.put("reward_map", state.iteration, *reward_map)
        along = demo_reward_artifact(state, self.task, self.demos, self.ctx.run.demo_ids, fn)
        if along is not None:
            self.put("reward_demos", state.iteration, *along)

    def on_finish(self, state: TrainingState) -> None:
        from workers.artifacts import best_policy_artifact, policy_artifact

        self.put("policy_final", state.iteration, *policy_artifact(state, self.task),
                  replace_kind=True)
        best = best_policy_artifact(state, self.task)
        if best is not None:
            self.put("policy_best", best[0], best[1], best[2], replace_kind=True)
        self._put_video(state)

    def _put_video(self, state: TrainingState) -> None:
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
        self.put("video", state.iteration, data, meta, replace_kind=True)
