"""GAIL (Ho & Ermon 2016), the imitation-only reference: a discriminator D(s, a) = P(expert)
and the generator reward −log(1 − D(s, a)); generator NPG (DAPG machinery with BC and the demo
term off by default). GAIL imitates rather than infers a reward, but its discriminator's
−log(1 − D) frozen is still a reward a policy can be trained on from scratch: the
fixed-reward test of Table 5.1 applies to it as to AIRL (`frozen_reward_fn`).
Must not import FastAPI or the store.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from backend.core.trajectory import Trajectory
from backend.learn.airl import AdversarialReward, frozen_copy
from backend.learn.base import CheckpointFn, EpisodeBatch, ProgressFn, Result
from backend.learn.configs import GAILConfig
from backend.learn.networks import GaussianMLPPolicy, mlp
from backend.learn.npg import run_policy_gradient
from backend.learn.state import TrainingState
from backend.sim.sampler import Sampler
from backend.sim.tasks import Task


class GAILDiscriminator(nn.Module):
    """logit D(s, a) from the concatenated observation and action."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], *,
                 seed: int | None = None) -> None:
        super().__init__()
        with torch.random.fork_rng():
            if seed is not None:
                torch.manual_seed(seed)
            self.net = mlp((obs_dim + act_dim, *hidden, 1), nn.ReLU)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """(N, obs_dim), (N, act_dim) → logits (N,)."""
        return self.net(torch.cat([obs, act], dim=-1)).squeeze(-1)


class GAILReward(AdversarialReward):
    """GAIL's discriminator; generator reward −log(1 − D) = softplus(logit)."""

    def __init__(self, cfg: GAILConfig, task: Task, demos: Sequence[Trajectory]) -> None:
        super().__init__(cfg, task, demos)
        self.network = GAILDiscriminator(task.obs_dim, task.act_dim, cfg.disc_hidden,
                                         seed=cfg.seed + 2)
        self._make_optimiser()

    def _logits(self, obs, act, next_obs, log_pi):
        return self.network(obs, act)

    def _raw_rewards(self, batch: EpisodeBatch, policy: GaussianMLPPolicy) -> np.ndarray:
        with torch.no_grad():
            logits = self.network(torch.as_tensor(batch.flat("observations")),
                                  torch.as_tensor(batch.flat("actions")))
            raw = F.softplus(logits).numpy()
        return raw.reshape(batch.n_episodes, batch.horizon)


def frozen_reward_fn(discriminator: GAILDiscriminator, mu: float = 0.0, sigma: float = 1.0
                     ) -> Callable[[EpisodeBatch], np.ndarray]:
    """A frozen copy of GAIL's reward softplus(logit D(s, a)) as a function of a batch →
    (N, T) rewards, normalised with fixed μ and σ (0 and 1: GAIL does not normalise)."""
    network = frozen_copy(discriminator)
    sigma = max(sigma, 1e-8)

    def reward(batch: EpisodeBatch) -> np.ndarray:
        with torch.no_grad():
            logits = network(torch.as_tensor(batch.flat("observations")),
                             torch.as_tensor(batch.flat("actions")))
        raw = F.softplus(logits).numpy().reshape(batch.n_episodes, batch.horizon)
        return (raw - mu) / sigma

    return reward


def train(cfg: GAILConfig, task: Task, demos: Sequence[Trajectory], sampler: Sampler, *,
          progress: ProgressFn | None = None, checkpoint: CheckpointFn | None = None,
          resume_from: TrainingState | None = None) -> Result:
    """GAIL with an NPG generator (DAPG terms configurable)."""
    if type(cfg) is not GAILConfig:
        raise TypeError(f"gail.train expects a GAILConfig, got {type(cfg).__name__}")
    return run_policy_gradient("gail", cfg, task, demos, sampler, progress=progress,
                               checkpoint=checkpoint, resume_from=resume_from,
                               reward_factory=lambda policy: GAILReward(cfg, task, demos))
