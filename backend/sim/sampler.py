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

import threading
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import mujoco
import numpy as np

from backend.core.trajectory import Trajectory
from backend.sim.constants import ENVS_PER_THREAD
from backend.sim.env import Simulation
from backend.sim.rollout import Rollout, episode_streams
from backend.sim.tasks import Task

__all__ = ["BatchPolicy", "Sampler", "SerialSampler", "ThreadedSampler",
           "batch_envs", "episode_streams", "make_sampler"]

# ENVS_PER_THREAD (backend.sim.constants, so the CLI can name it without importing MuJoCo):
# simulations each stepper thread (or sampler process) steps in lockstep by default. Fewer
# means more policy calls per control step; more means the thread cycles through more
# MjData/MjModel pairs each step, whose working sets (our reading of the timings, not
# measured directly) stop fitting in a core's 2 MB L2. Measured on the 2-core machine
# (2 threads, interleaved rounds, released DAPG policies, 100 sampled episodes): door
# 4,539 / 5,013 / 4,764 / 4,263 control steps/s with 4 / 8 / 16 / 25 per thread (8 fastest
# in 4 of 6 rounds, faster than 25 in 5 of 6); relocate 2,761 / 2,783 / 2,753 with 4 / 8 / 16.


def batch_envs(n_threads: int, requested: int | None = None, work: int | None = None) -> int:
    """Simulations to step together: `requested`, or ENVS_PER_THREAD per stepper thread, and
    no more than the `work` episodes a call will sample (unused simulations cost memory)."""
    n = requested if requested is not None else ENVS_PER_THREAD * max(1, n_threads)
    return max(1, min(n, work)) if work is not None else n


class BatchPolicy(Protocol):
    """actions = policy(observations (B, obs_dim), noise (B, act_dim) or None)."""

    def __call__(self, observations: np.ndarray, noise: np.ndarray | None) -> np.ndarray: ...


def _actions(policy: BatchPolicy, observations: np.ndarray, noise: np.ndarray | None,
             act_dim: int) -> np.ndarray:
    """The policy's actions for a batch, refused by shape unless (B, act_dim): numpy would
    otherwise broadcast one row to the whole batch."""
    actions = np.asarray(policy(observations, noise))
    if actions.shape != (observations.shape[0], act_dim):
        raise ValueError(f"policy returned actions of shape {actions.shape} for "
                         f"{observations.shape[0]} observations; expected "
                         f"{(observations.shape[0], act_dim)}")
    return actions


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
               horizon: int | None = None, record_state: bool = True,
               first_episode: int = 0) -> list[Trajectory]:
        """`n_episodes` episodes (in episode order). `initial_states[i]`, if given, replaces
        the seeded reset of episode i; `deterministic` uses the policy's mean action.
        `first_episode` numbers the episodes from there in the seeding scheme (a shard of a
        larger call: the Ray sampler gives each actor a range)."""

    def close(self) -> None:  # noqa: B027 - optional hook, most samplers hold nothing
        """Release threads/actors (no-op by default)."""

    def __enter__(self) -> Sampler:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- shared
    def _episode_start(self, i: int, seed: int, deterministic: bool,
                       initial_states: Sequence[dict[str, Any]] | None, horizon: int,
                       first_episode: int = 0) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """(initial state, action noise or None) of episode i: the seeding scheme."""
        layout_rng, noise_rng = episode_streams(seed, first_episode + i)
        if initial_states is not None:
            init = self.task.check_state(initial_states[i])
        else:
            init = self.task.sample_initial_state(layout_rng)
        noise = None if deterministic else noise_rng.standard_normal((horizon, self.task.act_dim))
        return init, noise

    def _new_episode(self, i: int, seed: int, deterministic: bool,
                     initial_states: Sequence[dict[str, Any]] | None, horizon: int,
                     record_state: bool, first_episode: int = 0) -> _Episode:
        init, noise = self._episode_start(i, seed, deterministic, initial_states, horizon,
                                          first_episode)
        nq, nv = self.task.model.nq, self.task.model.nv
        return _Episode(
            index=first_episode + i, init_state=init, noise=noise,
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

    def __init__(self, task: Task, *, sensors: bool | None = None) -> None:
        super().__init__(task)
        self.sim = Simulation(task, sensors=sensors)

    def sample(self, policy, n_episodes, *, seed, deterministic=False, initial_states=None,
               horizon=None, record_state=True, first_episode=0):
        self._check(n_episodes, initial_states)
        horizon = horizon or self.task.config.horizon
        out = []
        for i in range(n_episodes):
            init, noise = self._episode_start(i, seed, deterministic, initial_states, horizon,
                                              first_episode)
            episode = Rollout(self.sim, init, record_state=record_state)
            for t in range(horizon):
                step_noise = None if noise is None else noise[t:t + 1]
                episode.step(_actions(policy, episode.observation[None], step_noise,
                                      self.task.act_dim)[0])
            out.append(episode.trajectory())
        return out


class ThreadedSampler(Sampler):
    """Many simulations stepped by a pool of threads with batched policy calls.

    Each stepper thread owns `n_envs / n_threads` simulations and runs a batch of episodes on
    them in lockstep: one policy call for its whole batch per control step, then `mj_step` on
    each simulation (the GIL is released inside), then the observations and rewards of the
    whole batch from the simulations' MDP rows (`Task.mdp_views`). Threads never wait for
    each other during a batch — a global barrier per control step would make both cores
    wait for the slower half — and take the next batch of episodes from a shared queue; the
    last episodes are split evenly so that the threads finish together. The calling thread
    is stepper 0.
    """

    def __init__(self, task: Task, *, n_envs: int | None = None, n_threads: int = 2,
                 sensors: bool | None = None) -> None:
        super().__init__(task)
        if n_envs is None:
            n_envs = batch_envs(n_threads)
        if n_envs < 1 or n_threads < 1:
            raise ValueError(f"n_envs and n_threads must be >= 1, got {n_envs}, {n_threads}")
        self.n_threads = min(n_threads, n_envs)
        self.slots = max(1, n_envs // self.n_threads)
        self.n_envs = self.slots * self.n_threads
        self.sims = [[Simulation(task, sensors=sensors) for _ in range(self.slots)]
                     for _ in range(self.n_threads)]
        self._jobs: list[Any] = [None] * self.n_threads
        self._start = threading.Barrier(self.n_threads)
        self._done = threading.Barrier(self.n_threads)
        self._closed = False
        self._errors: list[BaseException] = []
        self._threads = [threading.Thread(target=self._loop, args=(k,), daemon=True,
                                          name=f"sampler-{k}")
                         for k in range(1, self.n_threads)]
        for thread in self._threads:
            thread.start()

    # Worker threads wait at `_start`, run their job for the current call, meet at `_done`.
    def _loop(self, k: int) -> None:
        while True:
            try:
                self._start.wait()
            except threading.BrokenBarrierError:
                return
            if self._closed:
                return
            try:
                self._jobs[k]()
            except BaseException as exc:  # surfaced in the calling thread after the call
                self._errors.append(exc)
            try:
                self._done.wait()
            except threading.BrokenBarrierError:
                return

    def sample(self, policy, n_episodes, *, seed, deterministic=False, initial_states=None,
               horizon=None, record_state=True, first_episode=0):
        if self._closed:
            raise RuntimeError("sampler is closed")
        self._check(n_episodes, initial_states)
        horizon = horizon or self.task.config.horizon
        results: list[Trajectory | None] = [None] * n_episodes
        lock = threading.Lock()
        next_episode = [0]

        def take_batch() -> list[int]:
            # Full batches while there is enough work for every thread; then an even split.
            with lock:
                start = next_episode[0]
                remaining = n_episodes - start
                if remaining <= 0:
                    return []
                size = self.slots if remaining >= self.n_threads * self.slots else \
                    max(1, -(-remaining // self.n_threads))
                next_episode[0] = start + min(size, remaining)
                return list(range(start, next_episode[0]))

        def stepper(k: int) -> None:
            while batch := take_batch():
                episodes = [self._new_episode(i, seed, deterministic, initial_states, horizon,
                                              record_state, first_episode) for i in batch]
                trajs = self._run_batch(policy, self.sims[k][:len(batch)], episodes, horizon,
                                        record_state)
                for i, traj in zip(batch, trajs, strict=True):
                    results[i] = traj

        for k in range(1, self.n_threads):
            self._jobs[k] = lambda k=k: stepper(k)
        self._start.wait()
        try:
            stepper(0)
        except BaseException as exc:
            self._errors.append(exc)
        finally:
            self._done.wait()
        if self._errors:
            error = self._errors[0]
            self._errors.clear()
            raise error
        return results  # type: ignore[return-value]

    def _run_batch(self, policy: BatchPolicy, sims: list[Simulation], episodes: list[_Episode],
                   horizon: int, record_state: bool) -> list[Trajectory]:
        # Per control step and simulation only the unavoidable work runs in Python: copy the
        # state (if recorded), set the controls, step, copy the MDP views into the batch's
        # rows. The policy, observations, rewards and the recording run once per step on the
        # whole batch; each Python segment holds the GIL the other stepper threads wait for.
        task = self.task
        count = len(episodes)
        nq = task.model.nq
        rows = np.empty((count, task.mdp_size))
        envs = []
        for j, (sim, ep) in enumerate(zip(sims, episodes, strict=True)):
            task.set_state(sim.model, sim.data, ep.init_state)
            views = task.mdp_views(sim.model, sim.data)
            np.concatenate(views, out=rows[j])
            envs.append((sim.model, sim.data, sim.data.ctrl, (sim.data.qpos, sim.data.qvel), views))
        obs = task.observe_rows(rows)
        noise = None if episodes[0].noise is None else np.stack([ep.noise for ep in episodes], axis=1)
        observations = np.empty((horizon, count, task.obs_dim))
        actions = np.empty((horizon, count, task.act_dim))
        rewards = np.empty((horizon, count))
        goals = np.empty((horizon, count), dtype=bool)
        states = np.empty((horizon, count, nq + task.model.nv)) if record_state else None
        act_mean, act_rng = task.act_mean, task.act_rng
        frame_skip = task.config.frame_skip
        concatenate, step = np.concatenate, mujoco.mj_step
        for t in range(horizon):
            observations[t] = obs
            actions[t] = _actions(policy, obs, None if noise is None else noise[t], task.act_dim)
            ctrl = act_mean + np.clip(actions[t], -1.0, 1.0) * act_rng
            for j, (model, data, data_ctrl, state_views, views) in enumerate(envs):
                if states is not None:
                    concatenate(state_views, out=states[t, j])
                data_ctrl[:] = ctrl[j]
                step(model, data, nstep=frame_skip)  # releases the GIL
                concatenate(views, out=rows[j])
            rewards[t], goals[t] = task.reward_rows(rows)
            obs = task.observe_rows(rows)
        for j, ep in enumerate(episodes):
            ep.observations[:] = observations[:, j]
            ep.actions[:] = actions[:, j]
            ep.rewards[:] = rewards[:, j]
            ep.goals[:] = goals[:, j]
            if states is not None:
                ep.qpos[:] = states[:, j, :nq]
                ep.qvel[:] = states[:, j, nq:]
        return [self._finish(ep, obs[j].copy()) for j, ep in enumerate(episodes)]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._start.abort()
        self._done.abort()
        for thread in self._threads:
            thread.join(timeout=5)


def _process_main(conn: Any, config: Any, n_envs: int) -> None:
    """Body of a ProcessSampler worker: a one-thread batched sampler serving requests."""
    import traceback

    from backend.sim.tasks import load

    values = config.to_dict()
    sampler = ThreadedSampler(load(values.pop("name"), **values), n_envs=n_envs, n_threads=1)
    while True:
        try:
            request = conn.recv()
        except EOFError:
            break
        if request is None:
            break
        policy, kwargs = request
        try:
            conn.send(("ok", sampler.sample(policy, **kwargs)))
        except Exception:  # reported to the caller, who raises it
            conn.send(("error", traceback.format_exc(limit=6)))
    sampler.close()


class ProcessSampler(Sampler):
    """Batched sampling in `n_procs` worker processes, each stepping `envs_per_proc`
    simulations in lockstep with one policy call per control step (a one-thread
    ThreadedSampler). Episodes are split in contiguous ranges with their global indices, so
    the result equals every other sampler's for the same seed.

    Why processes as well as threads: MuJoCo releases the GIL in mj_step, but each step
    still hands the GIL over twice, and a thread waits while another holds it; processes
    never wait. On the 2-core machine neither wins every time on contact-heavy relocate:
    0.857 / 0.870 / 0.880 of the physics ceiling with threads and 0.892 / 0.882 / 0.822
    with processes in three runs of benchmarks/sampler.py. The policy (a picklable
    numpy snapshot) is sent once per call and the trajectories come back pickled (~15 MB
    for 64 episodes, tens of ms against seconds of physics).
    """

    def __init__(self, task: Task, *, n_procs: int = 2,
                 envs_per_proc: int = ENVS_PER_THREAD) -> None:
        import multiprocessing as mp

        super().__init__(task)
        if n_procs < 1 or envs_per_proc < 1:
            raise ValueError(f"n_procs and envs_per_proc must be >= 1, got {n_procs}, {envs_per_proc}")
        ctx = mp.get_context("spawn")  # no fork of a process that may hold threads and locks
        self._conns, self._procs = [], []
        for k in range(n_procs):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_process_main, args=(child, task.config, envs_per_proc),
                               name=f"sampler-proc-{k}", daemon=True)
            proc.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)

    def sample(self, policy, n_episodes, *, seed, deterministic=False, initial_states=None,
               horizon=None, record_state=True, first_episode=0):
        if not self._procs:
            raise RuntimeError("sampler is closed")
        self._check(n_episodes, initial_states)
        bounds = np.linspace(0, n_episodes, len(self._procs) + 1).astype(int)
        busy = []
        for conn, lo, hi in zip(self._conns, bounds[:-1], bounds[1:], strict=True):
            if hi > lo:
                conn.send((policy, {
                    "n_episodes": int(hi - lo), "seed": seed, "deterministic": deterministic,
                    "initial_states": None if initial_states is None else list(initial_states[lo:hi]),
                    "horizon": horizon, "record_state": record_state,
                    "first_episode": first_episode + int(lo)}))
                busy.append(conn)
        results: list[Trajectory] = []
        errors = []
        for conn in busy:  # collect every answer, so no reply is left in a pipe
            try:
                status, payload = conn.recv()
            except EOFError:
                status, payload = "error", "sampler process died"
            if status == "ok":
                results.extend(payload)
            else:
                errors.append(payload)
        if errors:
            raise RuntimeError(f"sampling failed in a worker process:\n{errors[0]}")
        return results

    def close(self) -> None:
        for conn in self._conns:
            try:
                conn.send(None)
                conn.close()
            except (OSError, BrokenPipeError):
                pass
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
        self._conns, self._procs = [], []

    def __del__(self) -> None:
        if getattr(self, "_procs", None):
            self.close()



def make_sampler(task: Task, kind: str = "threaded", **kwargs: Any) -> Sampler:
    """Sampler by name: `serial`, `threaded` (default), `process` or `ray` (needs the ray
    extra)."""
    if kind == "serial":
        return SerialSampler(task)
    if kind == "threaded":
        return ThreadedSampler(task, **kwargs)
    if kind == "process":
        return ProcessSampler(task, **kwargs)
    if kind == "ray":
        from backend.sim.ray_sampler import RaySampler  # Ray is an optional dependency

        return RaySampler(task, **kwargs)
    raise ValueError(f"unknown sampler {kind!r}; expected serial, threaded, process or ray")
