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
from typing import Any

from backend.core.trajectory import Trajectory
from backend.learn.state import TrainingState
from backend.sim.ray_sampler import ensure_ray, task_from_config
from backend.sim.sampler import ThreadedSampler
from backend.sim.tasks import TaskConfig
from workers.executor import RunContext, RunExecution, execute_run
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
                  resume: bytes | None, channel: Any, sampler_threads: int,
                  frozen_reward: bytes | None = None) -> str:
    """The training, on a Ray worker: metrics, checkpoint bytes and the result go to `channel`."""
    import ray

    from backend.learn.configs import make_config
    from backend.learn.fixed_reward import FrozenReward
    from backend.learn.training import run_training
    cfg = make_config(run["algo"], run["config"])
    task = task_from_config(task_config)
    last_sent: list[TrainingState] = []

    def send(kind: str, payload: Any) -> None:
        # Blocking put: keeps the order and gives the driver back-pressure.
        if ray.get(channel.put.remote(kind, payload)) is not None:
            raise _StopRequested()

    def checkpoint(state: TrainingState) -> None:
        send("checkpoint", state.to_bytes())
        last_sent[:] = [state]

    with ThreadedSampler(task, n_threads=sampler_threads) as sampler:
        try:
            result = run_training(
                run["algo"], cfg, task, demos, sampler,
                progress=lambda metrics: send("metric", metrics), checkpoint=checkpoint,
                resume_from=None if resume is None else TrainingState.from_bytes(resume),
                frozen_reward=None if frozen_reward is None
                else FrozenReward.from_bytes(frozen_reward))
        except _StopRequested:
            return "stopped"
    # The final state is the last checkpoint (the learners checkpoint after the last
    # iteration): send it again only if it is not.
    send("result", None if last_sent and last_sent[0] is result.state else result.state.to_bytes())
    return "done"


class RayJobBackend(JobBackend):
    """Execute claimed runs as Ray tasks on a cluster; the driver keeps the store current
    through the same `execute_run` core as a local run."""

    name = "ray"

    def __init__(self, address: str | None = None, poll_seconds: float = 0.2) -> None:
        self.address = address
        self.poll_seconds = poll_seconds
        self.ray = ensure_ray(address)
        self._channel_cls = self.ray.remote(num_cpus=0)(_Channel)
        self._train = self.ray.remote(_train_remote)

    def execute(self, ctx: RunContext) -> str:
        ray, run = self.ray, ctx.run
        channel = self._channel_cls.remote()
        futures: list[Any] = []

        def train(execution: RunExecution) -> None:
            future = self._train.options(num_cpus=ctx.sampler_threads).remote(
                {"algo": run.algo, "config": run.config}, execution.task.config,
                execution.demos, execution.resume, channel, ctx.sampler_threads,
                None if execution.frozen_reward is None else execution.frozen_reward.to_bytes())
            futures.append(future)
            last: TrainingState | None = None
            while True:
                done, _ = ray.wait([future], timeout=self.poll_seconds)
                for kind, payload in ray.get(channel.drain.remote()):
                    if kind == "metric":
                        execution.metric(payload)
                    elif kind == "checkpoint":
                        last = TrainingState.from_bytes(payload)
                        execution.checkpoint(last, data=payload)
                    elif kind == "result":
                        final = last if payload is None else TrainingState.from_bytes(payload)
                        if final is None:
                            raise RuntimeError("the remote training sent no final state")
                        execution.finish(final)
                execution.check()
                if done:
                    ray.get(future)  # re-raise a remote failure
                    return

        def stop(reason: str) -> None:
            channel.request_stop.remote(reason)
            if futures:
                ray.get(futures[0])

        def abort() -> None:
            if futures:
                ray.cancel(futures[0], force=True)

        try:
            return execute_run(ctx, train, stop=stop, abort=abort,
                               where=f"; executing on Ray ({self.address or 'local cluster'})")
        finally:
            ray.kill(channel)

    def close(self) -> None:
        if self.ray.is_initialized():
            self.ray.shutdown()
