"""Rollout samplers behind one interface: serial, batched multi-threaded (and Ray, in workers/).

Seeding scheme (identical in every sampler): episode i of a `sample(seed=s)` call draws its
initial state and its action noise from `SeedSequence([s, i])` (spawned into a layout and a
noise stream), independently of how episodes are batched or which thread steps them. The
policy is a `BatchPolicy`: it maps a (B, obs_dim) batch and (B, act_dim) standard-normal noise
(or None for the mean action) to actions, row by row, so the same seed gives the same
trajectories in every sampler as long as the policy is batch-invariant (the numpy snapshots of
`backend.learn.networks` are).

The threaded sampler steps many simulations per control step: MuJoCo releases the GIL inside
`mj_step`, so `n_threads` Python threads keep that many cores busy with physics while the
policy is evaluated once per control step for the whole batch.

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

import itertools
import threading
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import mujoco
import numpy as np

from backend.core.trajectory import Trajectory
from backend.sim.env import Simulation
from backend.sim.tasks import Task


class BatchPolicy(Protocol):
    """actions = policy(observations (B, obs_dim), noise (B, act_dim) or None)."""

    def __call__(self, observations: np.ndarray, noise: np.ndarray | None) -> np.ndarray: ...


def episode_streams(seed: int, episode: int) -> tuple[np.random.Generator, np.random.Generator]:
    """The (layout, noise) generators of episode `episode` of a call seeded `seed`."""
    layout, noise = np.random.SeedSequence([int(seed), int(episode)]).spawn(2)
    return np.random.default_rng(layout), np.random.default_rng(noise)


@dataclass
class _Episode:
    """Buffers of one episode being sampled."""

    index: int
    init_state: dict[str, np.ndarray]
    noise: np.ndarray | None  # (H, act_dim)
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    goals: np.ndarray
    qpos: np.ndarray | None
    qvel: np.ndarray | None


class Sampler(ABC):
    """Collects episodes of a task under a policy."""

    def __init__(self, task: Task) -> None:
        self.task = task

    @abstractmethod
    def sample(self, policy: BatchPolicy, n_episodes: int, *, seed: int,
               deterministic: bool = False,
               initial_states: Sequence[dict[str, Any]] | None = None,
               horizon: int | None = None, record_state: bool = True) -> list[Trajectory]:
        """`n_episodes` episodes (in episode order). `initial_states[i]`, if given, replaces
        the seeded reset of episode i; `deterministic` uses the policy's mean action."""

    def close(self) -> None:  # noqa: B027 - optional hook, most samplers hold nothing
        """Release threads/actors (no-op by default)."""

    def __enter__(self) -> Sampler:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- shared
    def _new_episode(self, i: int, seed: int, deterministic: bool,
                     initial_states: Sequence[dict[str, Any]] | None, horizon: int,
                     record_state: bool) -> _Episode:
        layout_rng, noise_rng = episode_streams(seed, i)
        if initial_states is not None:
            init = self.task.check_state(initial_states[i])
        else:
            init = self.task.sample_initial_state(layout_rng)
        noise = None if deterministic else noise_rng.standard_normal((horizon, self.task.act_dim))
        nq, nv = self.task.model.nq, self.task.model.nv
        return _Episode(
            index=i, init_state=init, noise=noise,
            observations=np.empty((horizon, self.task.obs_dim)),
            actions=np.empty((horizon, self.task.act_dim)),
            rewards=np.empty(horizon), goals=np.empty(horizon, dtype=bool),
            qpos=np.empty((horizon, nq)) if record_state else None,
            qvel=np.empty((horizon, nv)) if record_state else None)

    def _finish(self, ep: _Episode, final_obs: np.ndarray) -> Trajectory:
        return Trajectory(task=self.task.name, observations=ep.observations, actions=ep.actions,
                          rewards=ep.rewards, goal_achieved=ep.goals, qpos=ep.qpos, qvel=ep.qvel,
                          init_state=ep.init_state, final_observation=final_obs)

    def _check(self, n_episodes: int, initial_states: Sequence[Any] | None) -> None:
        if n_episodes < 0:
            raise ValueError(f"n_episodes must be >= 0, got {n_episodes}")
        if initial_states is not None and len(initial_states) < n_episodes:
            raise ValueError(
                f"initial_states has {len(initial_states)} entries for {n_episodes} episodes")


class SerialSampler(Sampler):
    """One simulation, one episode after another, the policy called on a batch of one."""

    def __init__(self, task: Task) -> None:
        super().__init__(task)
        self.sim = Simulation(task)

    def sample(self, policy, n_episodes, *, seed, deterministic=False, initial_states=None,
               horizon=None, record_state=True):
        self._check(n_episodes, initial_states)
        horizon = horizon or self.task.config.horizon
        out = []
        task, sim = self.task, self.sim
        for i in range(n_episodes):
            ep = self._new_episode(i, seed, deterministic, initial_states, horizon, record_state)
            obs = sim.reset(ep.init_state)
            for t in range(horizon):
                noise = None if ep.noise is None else ep.noise[t:t + 1]
                action = policy(obs[None], noise)[0]
                ep.observations[t] = obs
                ep.actions[t] = action
                if record_state:
                    ep.qpos[t] = sim.data.qpos
                    ep.qvel[t] = sim.data.qvel
                sim.apply(action)
                ep.rewards[t], ep.goals[t] = task.reward(sim.model, sim.data)
                obs = task.observe(sim.model, sim.data)
            out.append(self._finish(ep, obs))
        return out


class ThreadedSampler(Sampler):
    """Many simulations stepped together by a pool of threads, one batched policy call per
    control step. The calling thread works as one of the `n_threads` steppers."""

    def __init__(self, task: Task, *, n_envs: int = 32, n_threads: int = 2) -> None:
        super().__init__(task)
        if n_envs < 1 or n_threads < 1:
            raise ValueError(f"n_envs and n_threads must be >= 1, got {n_envs}, {n_threads}")
        self.n_envs = n_envs
        self.n_threads = min(n_threads, n_envs)
        self.sims = [Simulation(task) for _ in range(n_envs)]
        self._work: list[Any] = [None] * self.n_threads
        self._start = threading.Barrier(self.n_threads)
        self._done = threading.Barrier(self.n_threads)
        self._closed = False
        self._error: BaseException | None = None
        self._threads = [threading.Thread(target=self._loop, args=(k,), daemon=True,
                                          name=f"sampler-{k}")
                         for k in range(1, self.n_threads)]
        for thread in self._threads:
            thread.start()

    # Each worker thread waits at `_start`, runs its share of the current job, meets at `_done`.
    def _loop(self, k: int) -> None:
        while True:
            try:
                self._start.wait()
            except threading.BrokenBarrierError:
                return
            if self._closed:
                return
            try:
                job = self._work[k]
                if job is not None:
                    job()
            except BaseException as exc:  # surfaced in the calling thread after the step
                self._error = exc
            try:
                self._done.wait()
            except threading.BrokenBarrierError:
                return

    def _run_parallel(self, jobs: list[Any]) -> None:
        """Run jobs[k] on stepper k (k = 0 is the calling thread) and wait for all."""
        for k in range(1, self.n_threads):
            self._work[k] = jobs[k]
        self._start.wait()
        try:
            if jobs[0] is not None:
                jobs[0]()
        finally:
            self._done.wait()
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def sample(self, policy, n_episodes, *, seed, deterministic=False, initial_states=None,
               horizon=None, record_state=True):
        if self._closed:
            raise RuntimeError("sampler is closed")
        self._check(n_episodes, initial_states)
        horizon = horizon or self.task.config.horizon
        results: list[Trajectory] = []
        for start in range(0, n_episodes, self.n_envs):
            count = min(self.n_envs, n_episodes - start)
            episodes = [self._new_episode(start + j, seed, deterministic, initial_states,
                                          horizon, record_state) for j in range(count)]
            results.extend(self._run_wave(policy, episodes, horizon, record_state))
        return results

    def _run_wave(self, policy: BatchPolicy, episodes: list[_Episode], horizon: int,
                  record_state: bool) -> list[Trajectory]:
        count = len(episodes)
        sims = self.sims[:count]
        task = self.task
        obs = np.empty((count, task.obs_dim))
        actions = np.empty((count, task.act_dim))
        bounds = np.linspace(0, count, self.n_threads + 1).astype(int)
        t_box = [0]

        def reset_share(lo: int, hi: int) -> None:
            for j in range(lo, hi):
                obs[j] = sims[j].reset(episodes[j].init_state)

        def step_share(lo: int, hi: int) -> None:
            t = t_box[0]
            for j in range(lo, hi):
                sim, ep = sims[j], episodes[j]
                model, data = sim.model, sim.data
                if record_state:
                    ep.qpos[t] = data.qpos
                    ep.qvel[t] = data.qvel
                data.ctrl[:] = task.scale_action(actions[j])
                mujoco.mj_step(model, data, nstep=sim.frame_skip)  # releases the GIL
                ep.rewards[t], ep.goals[t] = task.reward(model, data)
                obs[j] = task.observe(model, data)

        def shares(fn):
            return [(lambda lo=lo, hi=hi: fn(lo, hi)) if hi > lo else None
                    for lo, hi in itertools.pairwise(bounds)]

        self._run_parallel(shares(reset_share))
        step_jobs = shares(step_share)
        deterministic = episodes[0].noise is None
        noise = None if deterministic else np.empty((count, task.act_dim))
        for t in range(horizon):
            if noise is not None:
                for j, ep in enumerate(episodes):
                    noise[j] = ep.noise[t]
            actions[:] = policy(obs, noise)
            for j, ep in enumerate(episodes):
                ep.observations[t] = obs[j]
                ep.actions[t] = actions[j]
            t_box[0] = t
            self._run_parallel(step_jobs)
        return [self._finish(ep, obs[j].copy()) for j, ep in enumerate(episodes)]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._start.abort()
        self._done.abort()
        for thread in self._threads:
            thread.join(timeout=5)


def make_sampler(task: Task, kind: str = "threaded", **kwargs: Any) -> Sampler:
    """Sampler by name: `serial`, `threaded` (default) or `ray` (needs the ray extra)."""
    if kind == "serial":
        return SerialSampler(task)
    if kind == "threaded":
        return ThreadedSampler(task, **kwargs)
    if kind == "ray":
        from workers.ray_backend import RaySampler  # optional dependency

        return RaySampler(task, **kwargs)
    raise ValueError(f"unknown sampler {kind!r}; expected serial, threaded or ray")
