"""Rollout sampling on Ray actors (`RaySampler`): a sampler like the others, for clusters.

Episodes are sharded over actors by contiguous index ranges and each actor seeds episode i
exactly as every other sampler does, so a Ray run of a seed equals a serial one. Ray is an
optional dependency (`pip install "dexstudio[ray]"`), imported only when a Ray sampler is
made; running whole training runs on Ray is `workers.ray_backend`'s job.

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from backend.core.trajectory import Trajectory
from backend.sim.sampler import BatchPolicy, Sampler, ThreadedSampler, batch_envs
from backend.sim.tasks import Task, TaskConfig, load


def _ray():
    try:
        import ray
    except ModuleNotFoundError as exc:  # pragma: no cover - depends on the install
        raise RuntimeError('the Ray backend needs Ray: pip install "dexstudio[ray]"') from exc
    return ray


def task_from_config(config: TaskConfig) -> Task:
    """The task a `TaskConfig` describes (how a config crosses to a Ray process)."""
    values = config.to_dict()
    return load(values.pop("name"), **values)


def ensure_ray(address: str | None = None, **init_kwargs: Any) -> Any:
    """Connect to a cluster (`address`) or start a local one; returns the ray module."""
    ray = _ray()
    if not ray.is_initialized():
        ray.init(address=address, log_to_driver=False, include_dashboard=False, **init_kwargs)
    return ray


class _RolloutActor:
    """Holds a batched sampler of one task on a Ray worker."""

    def __init__(self, config: TaskConfig, n_envs: int, n_threads: int) -> None:
        self.sampler = ThreadedSampler(task_from_config(config), n_envs=n_envs,
                                       n_threads=n_threads)

    def sample(self, policy: BatchPolicy, n_episodes: int, seed: int, deterministic: bool,
               initial_states: Sequence[dict[str, Any]] | None, horizon: int | None,
               record_state: bool, first_episode: int) -> list[Trajectory]:
        return self.sampler.sample(policy, n_episodes, seed=seed, deterministic=deterministic,
                                   initial_states=initial_states, horizon=horizon,
                                   record_state=record_state, first_episode=first_episode)


class RaySampler(Sampler):
    """Episodes sharded over Ray actors by contiguous index ranges. Each actor seeds episode i
    exactly as every other sampler does, so the result equals a serial run of the same seed."""

    def __init__(self, task: Task, *, n_actors: int = 2, envs_per_actor: int | None = None,
                 threads_per_actor: int = 1, address: str | None = None) -> None:
        super().__init__(task)
        envs_per_actor = batch_envs(threads_per_actor, envs_per_actor)
        ray = ensure_ray(address)
        actor_cls = ray.remote(num_cpus=threads_per_actor)(_RolloutActor)
        self.actors = [actor_cls.remote(task.config, envs_per_actor, threads_per_actor)
                       for _ in range(n_actors)]

    def sample(self, policy, n_episodes, *, seed, deterministic=False, initial_states=None,
               horizon=None, record_state=True, first_episode=0):
        ray = _ray()
        self._check(n_episodes, initial_states)
        bounds = np.linspace(0, n_episodes, len(self.actors) + 1).astype(int)
        policy_ref = ray.put(policy)
        futures = []
        for actor, lo, hi in zip(self.actors, bounds[:-1], bounds[1:], strict=True):
            if hi > lo:
                states = None if initial_states is None else list(initial_states[lo:hi])
                futures.append(actor.sample.remote(policy_ref, int(hi - lo), seed, deterministic,
                                                   states, horizon, record_state,
                                                   first_episode + int(lo)))
        return [traj for chunk in ray.get(futures) for traj in chunk]

    def close(self) -> None:
        ray = _ray()
        for actor in self.actors:
            ray.kill(actor)
        self.actors = []
