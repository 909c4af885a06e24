"""Natural policy gradient (mjrl's NPG) and the policy-gradient loop that DAPG, AIRL and GAIL
reuse.

One iteration: sample `trajectories` episodes with a numpy snapshot of the policy → (learned
or true) rewards → GAE with the current value function → normalised advantages → vanilla
gradient (plus DAPG's demo term) → F⁻¹g by conjugate gradient with exact Fisher-vector
products → normalised step → value-function fit on the discounted returns → deterministic
evaluation. All torch work is batched over the whole iteration (no per-step Python loops).
Must not import FastAPI or the store.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np
import torch
from torch.func import functional_call, jvp, vjp

from backend.core.trajectory import Trajectory
from backend.learn import base, bc
from backend.learn.base import CheckpointFn, DemoArrays, EpisodeBatch, ProgressFn, Result
from backend.learn.configs import DAPGConfig, NPGConfig
from backend.learn.evaluation import evaluate
from backend.learn.maths import (
    cg_solve,
    dapg_demo_weight,
    discounted_returns,
    gae,
    normalise_advantages,
    npg_step_size,
)
from backend.learn.networks import GaussianMLPPolicy, ValueMLP
from backend.learn.state import TrainingState
from backend.sim.sampler import Sampler
from backend.sim.tasks import Task

log = logging.getLogger(__name__)


# ============================================================================ Fisher
def fisher_vector_product(policy: GaussianMLPPolicy, observations: torch.Tensor,
                          damping: float) -> Callable[[torch.Tensor], torch.Tensor]:
    """v ↦ (F + damping·I) v for the policy's Fisher matrix on observations (N, obs_dim).

    For a Gaussian with state-independent log-std the Fisher matrix (the Hessian of the mean
    KL) is block diagonal: J_μᵀ diag(σ⁻²) J_μ / N for the mean parameters and 2·I for
    log σ. The MLP's activations are computed once; each product is then one forward-mode
    pass (J_μ v) and one backward pass (J_μᵀ w) written out for the tanh MLP, about 5× faster
    than generic autodiff (`fisher_vector_product_autodiff`, the reference in the tests).
    v and the result are flat (n_params,) float64 vectors in `flat_parameters` order.
    """
    weights = [layer.weight.detach() for layer in policy.layers]
    biases = [layer.bias.detach() for layer in policy.layers]
    with torch.no_grad():
        h = (observations - policy.in_shift) / (policy.in_scale + 1e-8)
        inputs = [h]  # input of each layer
        for w, b in zip(weights[:-1], biases[:-1], strict=True):
            inputs.append(torch.tanh(torch.addmm(b, inputs[-1], w.T)))
        slopes = [1.0 - a * a for a in inputs[1:]]  # tanh' of each hidden layer
        # μ = out · out_scale + out_shift, so the output precision is out_scale² / σ².
        precision = torch.exp(-2.0 * policy.log_std.detach()) * policy.out_scale ** 2
    sizes = [n for w, b in zip(weights, biases, strict=True) for n in (w.numel(), b.numel())]
    n_mean = sum(sizes)
    count = observations.shape[0]
    last = len(weights) - 1

    def product(v: torch.Tensor) -> torch.Tensor:
        parts = torch.split(v[:n_mean], sizes)
        d_w = [parts[2 * i].reshape(weights[i].shape) for i in range(len(weights))]
        d_b = [parts[2 * i + 1] for i in range(len(weights))]
        with torch.no_grad():
            tangent = None
            for i in range(len(weights)):  # forward mode: J v
                z = torch.addmm(d_b[i], inputs[i], d_w[i].T)
                if tangent is not None:
                    z = z + tangent @ weights[i].T
                tangent = slopes[i] * z if i < last else z
            delta = tangent * precision / count
            grads: list[torch.Tensor] = []
            for i in range(last, -1, -1):  # reverse mode: Jᵀ w
                grads[:0] = [(delta.T @ inputs[i]).reshape(-1), delta.sum(0)]
                if i > 0:
                    delta = (delta @ weights[i]) * slopes[i - 1]
            return torch.cat([*grads, 2.0 * v[n_mean:]]) + damping * v

    return product


def fisher_vector_product_autodiff(policy: GaussianMLPPolicy, observations: torch.Tensor,
                                   damping: float) -> Callable[[torch.Tensor], torch.Tensor]:
    """Reference implementation of `fisher_vector_product` with torch.func (jvp + vjp)."""
    names = [n for n, _ in policy.named_parameters() if n != "log_std"]
    params = tuple(p.detach() for p in policy.mean_parameters())
    shapes = [p.shape for p in params]
    sizes = [p.numel() for p in params]
    n_mean = sum(sizes)
    count = observations.shape[0]
    inv_var = torch.exp(-2.0 * policy.log_std.detach())

    def mean_fn(*ps: torch.Tensor) -> torch.Tensor:
        return functional_call(policy, dict(zip(names, ps, strict=True)), (observations,))

    _, vjp_fn = vjp(mean_fn, *params)

    def product(v: torch.Tensor) -> torch.Tensor:
        tangents = tuple(t.reshape(s) for t, s in
                         zip(torch.split(v[:n_mean], sizes), shapes, strict=True))
        _, jv = jvp(mean_fn, params, tangents)
        grads = vjp_fn(jv * inv_var / count)
        mean_part = torch.cat([g.reshape(-1) for g in grads])
        return torch.cat([mean_part, 2.0 * v[n_mean:]]) + damping * v

    return product


def flat_gradient(objective: torch.Tensor, policy: GaussianMLPPolicy) -> torch.Tensor:
    """∇_θ objective as a flat vector in `flat_parameters` order."""
    params = [*policy.mean_parameters(), policy.log_std]
    grads = torch.autograd.grad(objective, params, allow_unused=True)
    return torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1)
                      for g, p in zip(grads, params, strict=True)])


# ============================================================================ updater
class PolicyGradientUpdater:
    """The NPG step and the value-function fit on one iteration's samples."""

    def __init__(self, cfg: NPGConfig, policy: GaussianMLPPolicy, value: ValueMLP) -> None:
        self.cfg = cfg
        self.policy = policy
        self.value = value
        self.value_optimiser = torch.optim.Adam(value.parameters(), lr=cfg.vf_lr,
                                                weight_decay=cfg.vf_weight_decay)

    def policy_step(self, observations: np.ndarray, actions: np.ndarray,
                    advantages: np.ndarray, demo_observations: np.ndarray | None = None,
                    demo_actions: np.ndarray | None = None,
                    demo_weight: float = 0.0) -> dict[str, float]:
        """One normalised NPG step. observations (N, obs_dim), actions (N, act_dim),
        advantages (N,) (already normalised); optional demo pairs (M, ·) weighted by
        `demo_weight` (DAPG, eq. 4.1 of the thesis: g = (Σ_π ∇log π·A + w Σ_D ∇log π)/N).
        The Fisher matrix uses the policy samples only (as mjrl)."""
        policy, cfg = self.policy, self.cfg
        obs = torch.as_tensor(observations)
        act = torch.as_tensor(actions)
        adv = torch.as_tensor(advantages)
        objective = (policy.log_prob(obs, act) * adv).sum()
        if demo_observations is not None and demo_weight != 0.0:
            demo_logp = policy.log_prob(torch.as_tensor(demo_observations),
                                        torch.as_tensor(demo_actions))
            objective = objective + demo_weight * demo_logp.sum()
        gradient = flat_gradient(objective / obs.shape[0], policy)
        with torch.no_grad():
            mean_old = policy(obs)
            log_std_old = policy.log_std.detach().clone()
        fvp = fisher_vector_product(policy, obs, cfg.damping)
        direction = cg_solve(fvp, gradient, iters=cfg.cg_iters, x0=gradient.clone())
        alpha = npg_step_size(gradient, direction, cfg.step_size)
        policy.set_flat_parameters(policy.flat_parameters() + alpha * direction)
        with torch.no_grad():
            kl = GaussianMLPPolicy.kl(mean_old, log_std_old, policy(obs), policy.log_std).mean()
        return {"kl": float(kl), "step_alpha": alpha}

    def fit_value(self, observations: np.ndarray, timesteps: np.ndarray, returns: np.ndarray,
                  rng: np.random.Generator) -> float:
        """`vf_epochs` epochs of MSE regression of V(s, t) on the returns (N,); returns the
        mean loss of the last epoch."""
        cfg = self.cfg
        feats = torch.as_tensor(ValueMLP.features(observations, timesteps))
        targets = torch.as_tensor(np.asarray(returns, dtype=np.float64))
        last = float("nan")
        for _ in range(cfg.vf_epochs):
            order = torch.as_tensor(rng.permutation(len(feats)))
            total = 0.0
            for start in range(0, len(feats), cfg.vf_batch_size):
                idx = order[start:start + cfg.vf_batch_size]
                loss = ((self.value(feats[idx]) - targets[idx]) ** 2).mean()
                self.value_optimiser.zero_grad()
                loss.backward()
                self.value_optimiser.step()
                total += float(loss.detach()) * len(idx)
            last = total / len(feats)
        return last


# ============================================================================ the loop
class RewardModel(Protocol):
    """A learned reward trained alongside the policy (AIRL, GAIL)."""

    def update(self, batch: EpisodeBatch, policy: GaussianMLPPolicy,
               iteration: int) -> dict[str, Any]:
        """Train on this iteration's samples; metric entries (disc_loss, ...)."""

    def rewards(self, batch: EpisodeBatch, policy: GaussianMLPPolicy) -> tuple[np.ndarray, dict]:
        """(N, T) rewards for the generator (normalised if configured) and their metrics."""

    def log_std_scale(self, iteration: int) -> float:
        """Factor on the sampling log σ (exploration temperature); 1 for none."""

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


RewardFactory = Callable[[GaussianMLPPolicy], RewardModel]


def run_policy_gradient(algo: str, cfg: NPGConfig, task: Task, demos: Sequence[Trajectory],
                        sampler: Sampler, *, progress: ProgressFn | None = None,
                        checkpoint: CheckpointFn | None = None,
                        resume_from: TrainingState | None = None,
                        reward_factory: RewardFactory | None = None,
                        frozen_reward: Callable[[EpisodeBatch], np.ndarray] | None = None
                        ) -> Result:
    """NPG (cfg an NPGConfig) or DAPG (a DAPGConfig: BC pre-training and the demo term),
    optionally on a reward model trained alongside (`reward_factory`, AIRL/GAIL) or on a
    frozen reward function of the batch (`frozen_reward`, the fixed-reward evaluation)."""
    torch.set_num_threads(1)  # the sampler's threads use the cores
    is_dapg = isinstance(cfg, DAPGConfig)
    demo_data = None
    if is_dapg and (cfg.bc_epochs > 0 or cfg.lambda0 > 0 or reward_factory is not None):
        demo_data = DemoArrays.from_trajectories(demos, task.obs_dim, task.act_dim)
    policy = GaussianMLPPolicy(task.obs_dim, task.act_dim, cfg.policy_hidden,
                               init_log_std=cfg.init_log_std, min_log_std=cfg.min_log_std,
                               seed=cfg.seed)
    value = ValueMLP(task.obs_dim, cfg.vf_hidden, seed=cfg.seed + 1)
    updater = PolicyGradientUpdater(cfg, policy, value)
    rng = base.make_rng(cfg.seed)
    reward_model = reward_factory(policy) if reward_factory is not None else None
    history: list[dict[str, Any]] = []
    initial: dict[str, Any] | None = None
    start, samples, wall0 = 0, 0, 0.0
    best = base.BestTracker()

    if resume_from is not None:
        resume = TrainingState.coerce(resume_from)
        resume.check(algo, task.name)
        policy.load_state_dict(resume.policy)
        value.load_state_dict(resume.parts["value"])
        updater.value_optimiser.load_state_dict(resume.parts["value_optim"])
        if reward_model is not None:
            reward_model.load_state_dict(resume.parts["reward_model"])
        base.set_rng_state(rng, resume.numpy_rng)
        torch.set_rng_state(resume.torch_rng)
        history = list(resume.history)
        initial = resume.initial_metrics
        best = base.BestTracker(resume.best)
        start, samples = resume.iteration, resume.samples
        wall0 = resume.wall_time_s
    clock = time.perf_counter()

    if resume_from is None and is_dapg and cfg.bc_epochs > 0 and demo_data is not None:
        losses = bc.pretrain(policy, demo_data, epochs=cfg.bc_epochs, lr=cfg.bc_lr,
                             batch_size=cfg.bc_batch_size, rng=rng,
                             transforms=cfg.bc_transforms)
        initial = base.empty_metrics(0)
        initial.update(bc_loss=losses[-1], samples=0, entropy=float(policy.entropy().detach()),
                       log_std_mean=float(policy.log_std.detach().mean()))
        if cfg.eval_episodes > 0:
            ev = evaluate(policy, task, sampler, cfg.eval_episodes, seed=cfg.eval_seed)
            initial.update(success_rate=ev.success_rate, eval_return_mean=ev.return_mean)
        initial["wall_time_s"] = time.perf_counter() - clock
        log.info("%s: BC pre-training done, loss %.4f, success %s", algo, losses[-1],
                 initial["success_rate"])

    def state(iteration: int, wall: float) -> TrainingState:
        return TrainingState(**base.detached_copy({
            "algo": algo, "task": task.name, "config": cfg.to_dict(), "iteration": iteration,
            "samples": samples, "wall_time_s": wall, "policy": policy.state_dict(),
            "numpy_rng": base.rng_state(rng), "torch_rng": torch.get_rng_state(),
            "history": history, "initial_metrics": initial, "best": best.best,
            "parts": {"value": value.state_dict(),
                      "value_optim": updater.value_optimiser.state_dict(),
                      "reward_model": None if reward_model is None
                      else reward_model.state_dict()}}))

    final_state: TrainingState | None = None
    for it in range(start, cfg.iterations):
        record = base.empty_metrics(it + 1)
        scale = reward_model.log_std_scale(it) if reward_model is not None else 1.0
        trajs = sampler.sample(policy.snapshot(scale), cfg.trajectories,
                               seed=base.iteration_seed(cfg.seed, it), record_state=False)
        batch = EpisodeBatch.from_trajectories(trajs)
        samples += batch.size
        true_returns = batch.rewards.sum(1)
        record.update(
            train_success_rate=float(np.mean([task.episode_success(g) for g in batch.goals])),
            return_mean=float(true_returns.mean()), return_min=float(true_returns.min()),
            return_max=float(true_returns.max()))

        if reward_model is not None:
            record.update(reward_model.update(batch, policy, it))
            rewards, reward_stats = reward_model.rewards(batch, policy)
            record.update(reward_stats, reward_true_corr=base.correlation(rewards, batch.rewards))
        elif frozen_reward is not None:
            rewards = frozen_reward(batch)
            record.update(learned_reward_mean=float(rewards.mean()),
                          learned_reward_std=float(rewards.std()))
        else:
            rewards = batch.rewards

        obs = batch.flat("observations")
        act = batch.flat("actions")
        steps = batch.timesteps().reshape(-1)
        values = value.predict(obs, steps).reshape(batch.n_episodes, batch.horizon)
        last_values = value.predict(batch.next_observations[:, -1],
                                    np.full(batch.n_episodes, batch.horizon))
        advantages = gae(rewards, values, last_values, cfg.gamma, cfg.gae_lambda).reshape(-1)
        advantages = normalise_advantages(advantages)
        returns = discounted_returns(rewards, cfg.gamma).reshape(-1)

        demo_weight = 0.0
        if is_dapg and cfg.lambda0 > 0 and demo_data is not None:
            demo_weight = dapg_demo_weight(it, cfg.lambda0, cfg.lambda1, cfg.demo_weight_form,
                                           advantages)
        step = updater.policy_step(
            obs, act, advantages,
            None if demo_data is None else demo_data.observations,
            None if demo_data is None else demo_data.actions, demo_weight)
        vf_loss = updater.fit_value(obs, steps, returns, rng)
        record.update(step, demo_weight=demo_weight if is_dapg else None, vf_loss=vf_loss,
                      entropy=float(policy.entropy().detach()),
                      log_std_mean=float(policy.log_std.detach().mean()), samples=samples)
        if cfg.eval_episodes > 0:
            ev = evaluate(policy, task, sampler, cfg.eval_episodes, seed=cfg.eval_seed)
            record.update(success_rate=ev.success_rate, eval_return_mean=ev.return_mean)
        else:
            record["success_rate"] = record["train_success_rate"]
        record["wall_time_s"] = wall0 + time.perf_counter() - clock
        best.update(it + 1, record["success_rate"], policy)
        history.append(record)
        if progress is not None:
            progress(dict(record))
        if checkpoint is not None and base.is_checkpoint(it + 1, cfg.checkpoint_every,
                                                         cfg.iterations):
            final_state = state(it + 1, record["wall_time_s"])
            checkpoint(final_state)
    if final_state is None:
        final_state = state(cfg.iterations, wall0 + time.perf_counter() - clock)
    return Result(algo=algo, config=cfg, policy=policy, history=history, state=final_state,
                  reward_model=reward_model, initial_metrics=initial, best=best.best)


def train(cfg: NPGConfig, task: Task, demos: Sequence[Trajectory], sampler: Sampler, *,
          progress: ProgressFn | None = None, checkpoint: CheckpointFn | None = None,
          resume_from: TrainingState | None = None) -> Result:
    """NPG from scratch on the task's reward (demonstrations are ignored)."""
    if type(cfg) is not NPGConfig:
        raise TypeError(f"npg.train expects an NPGConfig, got {type(cfg).__name__}")
    return run_policy_gradient("npg", cfg, task, demos, sampler, progress=progress,
                               checkpoint=checkpoint, resume_from=resume_from)
