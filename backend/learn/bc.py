"""Behaviour cloning: fit the policy's mean action (MSE) or its likelihood (NLL) to the
demonstrated (state, action) pairs, with input/output normalisation from the demos (mjrl).

Used on its own (`train`) and as DAPG's pre-training (`behaviour_clone`).
Must not import FastAPI or the store.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from backend.core.trajectory import Trajectory
from backend.learn import base
from backend.learn.base import CheckpointFn, DemoArrays, ProgressFn, Result
from backend.learn.configs import BCConfig
from backend.learn.evaluation import evaluate
from backend.learn.networks import GaussianMLPPolicy
from backend.learn.state import TrainingState
from backend.sim.sampler import Sampler
from backend.sim.tasks import Task

log = logging.getLogger(__name__)

# Demo dimensions that barely move would blow up (x − shift)/scale off the demo manifold.
_MIN_SCALE = 1e-2


def normalisation_from_demos(observations: np.ndarray, actions: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(in_shift, in_scale, out_shift, out_scale) = mean/std of observations (M, obs_dim)
    and actions (M, act_dim); scales are floored at 1e-2."""
    return (observations.mean(0), np.maximum(observations.std(0), _MIN_SCALE),
            actions.mean(0), np.maximum(actions.std(0), _MIN_SCALE))


def bc_loss(policy: GaussianMLPPolicy, obs: torch.Tensor, act: torch.Tensor,
            loss: str) -> torch.Tensor:
    """Mean BC loss over a minibatch: `mse` of the mean action or Gaussian `nll`."""
    if loss == "mse":
        return ((policy(obs) - act) ** 2).mean()
    return -policy.log_prob(obs, act).mean()


def behaviour_clone(policy: GaussianMLPPolicy, observations: np.ndarray, actions: np.ndarray,
                    *, epochs: int, lr: float, batch_size: int, loss: str,
                    rng: np.random.Generator,
                    optimiser: torch.optim.Optimizer | None = None) -> list[float]:
    """Train `policy` on demo pairs (M, obs_dim) / (M, act_dim) for `epochs` epochs of
    shuffled minibatches; returns the mean loss of each epoch."""
    obs = torch.as_tensor(observations, dtype=torch.float64)
    act = torch.as_tensor(actions, dtype=torch.float64)
    params = list(policy.parameters()) if loss == "nll" else policy.mean_parameters()
    optimiser = optimiser or torch.optim.Adam(params, lr=lr)
    losses = []
    for _ in range(epochs):
        order = torch.as_tensor(rng.permutation(len(obs)))
        total, count = 0.0, 0
        for start in range(0, len(obs), batch_size):
            idx = order[start:start + batch_size]
            value = bc_loss(policy, obs[idx], act[idx], loss)
            optimiser.zero_grad()
            value.backward()
            optimiser.step()
            policy.clamp_log_std_()
            total += float(value.detach()) * len(idx)
            count += len(idx)
        losses.append(total / max(count, 1))
    return losses


def set_log_std_from_data(policy: GaussianMLPPolicy, actions: np.ndarray) -> None:
    """mjrl's `set_variance_with_data`: log σ = log(std of the demonstrated actions) (set, not
    added: the same as adding only when init_log_std is 0), then the log-std floor."""
    with torch.no_grad():
        policy.log_std.copy_(torch.as_tensor(np.log(actions.std(0) + 1e-12)))
    policy.clamp_log_std_()


def pretrain(policy: GaussianMLPPolicy, demos: DemoArrays, *, epochs: int, lr: float,
             batch_size: int, rng: np.random.Generator, transforms: bool = True) -> list[float]:
    """DAPG's BC initialisation as in the released job script: with `transforms` the
    input/output normalisation comes from the demos and log σ = log(std of the demo actions)
    (compute/set_transformations and set_variance_with_data, all before training), then
    `epochs` MSE epochs (which leave log σ alone); without it the policy sees raw
    observations and keeps its initial log σ."""
    if transforms:
        policy.set_normalisation(*normalisation_from_demos(demos.observations, demos.actions))
        set_log_std_from_data(policy, demos.actions)
    return behaviour_clone(policy, demos.observations, demos.actions, epochs=epochs, lr=lr,
                           batch_size=batch_size, loss="mse", rng=rng)


def train(cfg: BCConfig, task: Task, demos: Sequence[Trajectory], sampler: Sampler, *,
          progress: ProgressFn | None = None, checkpoint: CheckpointFn | None = None,
          resume_from: TrainingState | None = None) -> Result:
    """Behaviour cloning for `cfg.epochs` epochs; one progress record per epoch (success
    from a deterministic evaluation of `cfg.eval_episodes` episodes)."""
    torch.set_num_threads(1)
    data = DemoArrays.from_trajectories(demos, task.obs_dim, task.act_dim)
    policy = GaussianMLPPolicy(task.obs_dim, task.act_dim, cfg.policy_hidden,
                               init_log_std=cfg.init_log_std, min_log_std=cfg.min_log_std,
                               seed=cfg.seed)
    policy.set_normalisation(*normalisation_from_demos(data.observations, data.actions))
    params = list(policy.parameters()) if cfg.loss == "nll" else policy.mean_parameters()
    optimiser = torch.optim.Adam(params, lr=cfg.lr)
    rng = base.make_rng(cfg.seed)
    history: list[dict[str, Any]] = []
    start_epoch, wall0 = 0, 0.0
    best = base.BestTracker()
    if resume_from is not None:
        resume = TrainingState.coerce(resume_from)
        resume.check("bc", task.name)
        policy.load_state_dict(resume.policy)
        optimiser.load_state_dict(resume.parts["optimiser"])
        base.set_rng_state(rng, resume.numpy_rng)
        torch.set_rng_state(resume.torch_rng)
        history = list(resume.history)
        start_epoch, wall0 = resume.iteration, resume.wall_time_s
        best = base.BestTracker(resume.best)
    clock = time.perf_counter()

    def state(epoch: int, wall: float) -> TrainingState:
        return TrainingState(**base.detached_copy({
            "algo": "bc", "task": task.name, "config": cfg.to_dict(), "iteration": epoch,
            "samples": 0, "wall_time_s": wall, "policy": policy.state_dict(),
            "numpy_rng": base.rng_state(rng), "torch_rng": torch.get_rng_state(),
            "history": history, "best": best.best,
            "parts": {"optimiser": optimiser.state_dict()}}))

    final_state: TrainingState | None = None
    for epoch in range(start_epoch, cfg.epochs):
        (loss,) = behaviour_clone(policy, data.observations, data.actions, epochs=1, lr=cfg.lr,
                                  batch_size=cfg.batch_size, loss=cfg.loss, rng=rng,
                                  optimiser=optimiser)
        last = epoch + 1 == cfg.epochs
        if last and cfg.loss == "mse" and cfg.log_std_from_data:
            set_log_std_from_data(policy, data.actions)
        record = base.empty_metrics(epoch + 1)
        record.update(bc_loss=loss, samples=0, entropy=float(policy.entropy().detach()),
                      log_std_mean=float(policy.log_std.detach().mean()))
        if cfg.eval_episodes > 0:
            ev = evaluate(policy, task, sampler, cfg.eval_episodes, seed=cfg.eval_seed)
            record.update(success_rate=ev.success_rate, eval_return_mean=ev.return_mean)
        record["wall_time_s"] = wall0 + time.perf_counter() - clock
        best.update(epoch + 1, record["success_rate"], policy)
        history.append(record)
        if progress is not None:
            progress(dict(record))
        if checkpoint is not None and base.is_checkpoint(epoch + 1, cfg.checkpoint_every,
                                                         cfg.epochs):
            final_state = state(epoch + 1, record["wall_time_s"])
            checkpoint(final_state)
    if final_state is None:
        final_state = state(cfg.epochs, wall0 + time.perf_counter() - clock)
    return Result(algo="bc", config=cfg, policy=policy, history=history, state=final_state,
                  best=best.best)
