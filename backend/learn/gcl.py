"""Guided cost learning (Finn, Levine, Abbeel 2016), the third IRL method of thesis fig. 5.3.

A learned cost c_ψ(s) of the state (or of its task-specific part, with state masking as in
AIRL); a trajectory's cost c(τ) = Σ_t c(s_t). The cost minimises the sample-based
maximum-entropy IRL objective (thesis eq. 3.2, the paper's eq. 3)

    L(ψ) = 1/N Σ_{τ ∈ demos} c(τ) + log 1/M Σ_{τ_j ∈ samples} z_j exp(−c(τ_j)),

where the samples are the policy's recent trajectories *and* the demos (the paper adds the
demos to the background samples), each importance-weighted by z_j = 1/q(τ_j): q is the
probability of the trajectory's actions under the policy that would draw it — the policy
that did, for a policy sample; the current policy, for a demo — so log z_j = −Σ_t log π(a_t|s_t)
(the dynamics cancel in the weights' ratios). Optional regularisers of the paper's section 4.2:
`lcr` (local constant rate: the cost's second differences along every trajectory) and `mono`
(the cost should fall along the demos). The generator is DAPG (as the thesis's AIRL) on the
reward −c(s').

Pure pieces: `gcl_loss` (checked against its closed-form gradient in the tests),
`lcr_penalty`, `mono_penalty`. Must not import FastAPI or the store.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from backend.core.trajectory import Trajectory
from backend.learn import base
from backend.learn.airl import frozen_copy, reward_inputs
from backend.learn.base import CheckpointFn, EpisodeBatch, ProgressFn, Result
from backend.learn.configs import GCLConfig
from backend.learn.maths import RewardNormaliser
from backend.learn.networks import GaussianMLPPolicy, mlp
from backend.learn.npg import run_policy_gradient
from backend.learn.state import TrainingState
from backend.sim.sampler import Sampler
from backend.sim.tasks import Task


# ============================================================================ the objective
def gcl_loss(demo_costs: torch.Tensor, sample_costs: torch.Tensor,
             sample_log_q: torch.Tensor) -> torch.Tensor:
    """L = mean(demo_costs) + log mean_j exp(−c_j − log q_j): demo_costs (N,), sample_costs
    (M,) trajectory costs; sample_log_q (M,) log q(τ_j) of each sample (no gradient). The
    log-sum-exp is computed stably (z_j spans thousands of nats over 200-step trajectories)."""
    weights = -sample_costs - sample_log_q
    return demo_costs.mean() + torch.logsumexp(weights, 0) - math.log(sample_costs.shape[0])


def lcr_penalty(step_costs: torch.Tensor) -> torch.Tensor:
    """Local constant rate (paper eq. 6): Σ_t ((c_{t+1} − c_t) − (c_t − c_{t−1}))², averaged
    over trajectories. step_costs (B, T) → scalar."""
    if step_costs.shape[1] < 3:
        return step_costs.sum() * 0.0
    second = step_costs[:, 2:] - 2.0 * step_costs[:, 1:-1] + step_costs[:, :-2]
    return (second ** 2).sum(1).mean()


def mono_penalty(demo_step_costs: torch.Tensor) -> torch.Tensor:
    """Monotonic decrease along the demos (paper eq. 7): Σ_t max(0, c_t − c_{t−1} − 1)²,
    averaged over demos. (B, T) → scalar."""
    if demo_step_costs.shape[1] < 2:
        return demo_step_costs.sum() * 0.0
    rise = demo_step_costs[:, 1:] - demo_step_costs[:, :-1] - 1.0
    return (F.relu(rise) ** 2).sum(1).mean()


# ============================================================================ the cost
class GCLCostNetwork(nn.Module):
    """c(s) on (obs[mask_start:mask_stop] − in_shift) / in_scale (the AIRL reward's inputs)."""

    def __init__(self, obs_dim: int, hidden: Sequence[int], mask_start: int = 0,
                 mask_stop: int | None = None, *, seed: int | None = None) -> None:
        super().__init__()
        stop = obs_dim if mask_stop is None else int(mask_stop)
        self.mask_start, self.mask_stop = int(mask_start), stop
        width = stop - self.mask_start
        with torch.random.fork_rng():
            if seed is not None:
                torch.manual_seed(seed)
            self.net = mlp((width, *hidden, 1), nn.ReLU)
        self.register_buffer("in_shift", torch.zeros(width, dtype=torch.float64))
        self.register_buffer("in_scale", torch.ones(width, dtype=torch.float64))

    def set_input_normalisation(self, observations: np.ndarray) -> None:
        x = np.asarray(observations, dtype=np.float64)[:, self.mask_start:self.mask_stop]
        std = x.std(0)
        with torch.no_grad():
            self.in_shift.copy_(torch.as_tensor(x.mean(0)))
            self.in_scale.copy_(torch.as_tensor(np.where(std > 1e-6, std, 1.0)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Cost of observations (..., obs_dim) → (...)."""
        x = (obs[..., self.mask_start:self.mask_stop] - self.in_shift) / self.in_scale
        return self.net(x).squeeze(-1)


def state_reward_fn(network: GCLCostNetwork) -> Callable[[np.ndarray], np.ndarray]:
    """−c as a numpy function observations (N, obs_dim) → (N,) (reward maps)."""
    def reward(observations: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return -network(torch.as_tensor(np.asarray(observations, np.float64))).numpy()
    return reward


class GCLCost:
    """The cost trained alongside the generator (npg.RewardModel)."""

    def __init__(self, cfg: GCLConfig, task: Task, demos: Sequence[Trajectory]) -> None:
        self.cfg = cfg
        self.task = task
        horizon = task.config.horizon
        # Demos as trajectories of at most the task's horizon, like the policy's samples.
        self.demos = [(d.observations[:horizon], d.actions[:horizon],
                       d.next_observations()[:horizon]) for d in demos]
        if not self.demos:
            raise ValueError("GCL learns from demonstrations; none were given")
        self.rng = base.make_rng(cfg.seed, purpose=1)
        start, stop = reward_inputs(cfg, task)
        self.network = GCLCostNetwork(task.obs_dim, cfg.cost_hidden, start, stop,
                                      seed=cfg.seed + 2)
        if cfg.cost_input_norm:
            self.network.set_input_normalisation(np.concatenate([o for o, _, _ in self.demos]))
        self.optimiser = torch.optim.Adam(self.network.parameters(), lr=cfg.cost_lr)
        self.normaliser = RewardNormaliser(cfg.norm_beta if cfg.normalise_reward else 0.0)

    # ------------------------------------------------------------ npg.RewardModel
    def log_std_scale(self, iteration: int) -> float:
        return 1.0

    def update(self, batch: EpisodeBatch, policy: GaussianMLPPolicy,
               iteration: int) -> dict[str, Any]:
        """`cost_steps` gradient steps on minibatches of demo and sample trajectories."""
        cfg, rng = self.cfg, self.rng
        sample_obs = torch.as_tensor(batch.next_observations)  # (M, T, obs_dim): s' of each step
        with torch.no_grad():
            # The update runs before the policy step: `policy` is the one that drew the batch.
            sample_log_q = policy.log_prob(torch.as_tensor(batch.observations),
                                           torch.as_tensor(batch.actions)).sum(-1)
            demo_log_q = torch.stack([
                policy.log_prob(torch.as_tensor(o), torch.as_tensor(a)).sum()
                for o, a, _ in self.demos])
        demo_next = [torch.as_tensor(n) for _, _, n in self.demos]
        losses, lcrs, monos = [], [], []
        for _ in range(cfg.cost_steps + (cfg.cost_warmup_steps if iteration == 0 else 0)):
            di = rng.integers(0, len(self.demos), min(cfg.demo_batch, len(self.demos)))
            si = rng.integers(0, batch.n_episodes, min(cfg.sample_batch, batch.n_episodes))
            demo_steps = [self.network(demo_next[i]) for i in di]
            demo_costs = torch.stack([c.sum() for c in demo_steps])
            sample_steps = self.network(sample_obs[si])  # (m, T)
            # The demos join the background samples (the paper's section 4.1), weighted by
            # their probability under the current policy.
            costs = torch.cat([sample_steps.sum(1), demo_costs])
            log_q = torch.cat([sample_log_q[si], demo_log_q[di]])
            loss = gcl_loss(demo_costs, costs, log_q)
            if cfg.lcr_weight > 0:
                lcr = lcr_penalty(sample_steps) + torch.stack(
                    [lcr_penalty(c[None]) for c in demo_steps]).mean()
                loss = loss + cfg.lcr_weight * lcr
                lcrs.append(float(lcr.detach()))
            if cfg.mono_weight > 0:
                mono = torch.stack([mono_penalty(c[None]) for c in demo_steps]).mean()
                loss = loss + cfg.mono_weight * mono
                monos.append(float(mono.detach()))
            self.optimiser.zero_grad()
            loss.backward()
            self.optimiser.step()
            losses.append(float(loss.detach()))
        with torch.no_grad():
            demo_mean = float(torch.stack([self.network(n).mean() for n in demo_next]).mean())
            sample_mean = float(self.network(sample_obs).mean())
        return {"disc_loss": float(np.mean(losses)), "disc_updated": True,
                "cost_demo_mean": demo_mean, "cost_sample_mean": sample_mean,
                **({"cost_lcr": float(np.mean(lcrs))} if lcrs else {}),
                **({"cost_mono": float(np.mean(monos))} if monos else {})}

    def rewards(self, batch: EpisodeBatch, policy: GaussianMLPPolicy) -> tuple[np.ndarray, dict]:
        """(N, T) rewards −c(s') (normalised if configured) and their statistics."""
        with torch.no_grad():
            raw = -self.network(torch.as_tensor(batch.next_observations)).numpy()
        stats = {"learned_reward_mean": float(raw.mean()), "learned_reward_std": float(raw.std())}
        out = raw
        if self.normaliser.beta > 0:
            self.normaliser.update(raw)
            out = self.normaliser.normalise(raw)
        stats.update(norm_mu=self.normaliser.mu, norm_sigma=self.normaliser.sigma)
        return out, stats

    def state_reward(self, observations: np.ndarray) -> np.ndarray:
        """−c of observations (N, obs_dim) → (N,) (reward maps, fixed-reward training)."""
        return state_reward_fn(self.network)(observations)

    def state_dict(self) -> dict[str, Any]:
        return {"network": self.network.state_dict(), "optimiser": self.optimiser.state_dict(),
                "normaliser": self.normaliser.state_dict(), "rng": base.rng_state(self.rng)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.network.load_state_dict(state["network"])
        self.optimiser.load_state_dict(state["optimiser"])
        self.normaliser.load_state_dict(state["normaliser"])
        base.set_rng_state(self.rng, state["rng"])


def cost_network(cfg: GCLConfig, task: Task, network: dict[str, torch.Tensor]) -> GCLCostNetwork:
    """GCL's cost network for `task` with the given weights (masking as `cfg` says)."""
    cost = GCLCostNetwork(task.obs_dim, cfg.cost_hidden, *reward_inputs(cfg, task))
    cost.load_state_dict(dict(network))
    return cost


def frozen_reward_fn(network: GCLCostNetwork, mu: float, sigma: float
                     ) -> Callable[[EpisodeBatch], np.ndarray]:
    """A frozen copy of GCL's reward −c(s') as a function of a batch → (N, T), normalised with
    fixed μ and σ."""
    frozen = frozen_copy(network)
    sigma = max(sigma, 1e-8)

    def reward(batch: EpisodeBatch) -> np.ndarray:
        with torch.no_grad():
            raw = -frozen(torch.as_tensor(batch.next_observations)).numpy()
        return (raw - mu) / sigma

    return reward


def train(cfg: GCLConfig, task: Task, demos: Sequence[Trajectory], sampler: Sampler, *,
          progress: ProgressFn | None = None, checkpoint: CheckpointFn | None = None,
          resume_from: TrainingState | None = None) -> Result:
    """GCL with a DAPG generator on −c; the result's `reward_model` is the `GCLCost`."""
    if type(cfg) is not GCLConfig:
        raise TypeError(f"gcl.train expects a GCLConfig, got {type(cfg).__name__}")
    return run_policy_gradient("gcl", cfg, task, demos, sampler, progress=progress,
                               checkpoint=checkpoint, resume_from=resume_from,
                               reward_factory=lambda policy: GCLCost(cfg, task, demos))
