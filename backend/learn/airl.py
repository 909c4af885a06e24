"""Adversarial inverse RL (Fu et al. 2018) with a state-only reward, and the thesis's extensions.

Discriminator D(s, a, s') = exp(f) / (exp(f) + π(a|s)) with f = g(s) + γ h(s') − h(s); g (the
reward) and h (the shaping term) are 2×64 ReLU MLPs of the state, or of its task-specific part
with state masking (thesis 4.4). The generator is DAPG (`npg.run_policy_gradient`) on the
learned reward. The thesis's extensions, each a config switch: reward normalisation (4.1, eq.
4.6), sample augmentation by z-rotation (4.2), noise samples (5.6, A.2), state masking (4.4),
exploration temperature (4.3, eq. 4.8-4.9); and one not in the thesis, standardising g's and
h's inputs with the expert observations' mean/std (`disc_input_norm`). `AdversarialReward` is
the part shared with GAIL.
Must not import FastAPI or the store.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from backend.core.trajectory import Trajectory
from backend.learn import base
from backend.learn.base import CheckpointFn, DemoArrays, EpisodeBatch, ProgressFn, Result
from backend.learn.configs import AIRLConfig
from backend.learn.maths import RewardNormaliser, airl_logits, rotate_z, rotation_frame
from backend.learn.networks import GaussianMLPPolicy, mlp
from backend.learn.npg import run_policy_gradient
from backend.learn.state import TrainingState
from backend.sim.sampler import Sampler
from backend.sim.tasks import Task

ModuleT = TypeVar("ModuleT", bound=nn.Module)


def reward_inputs(cfg: Any, task: Task) -> tuple[int, int | None]:
    """(start, stop) of the observation columns the learned reward sees: all of them, or
    with state masking (thesis 4.4) the task-specific ones, obs[mask_start:v1 obs_dim] — a
    velocity-control task's joint velocities after them are the hand's, not the task's."""
    if not cfg.state_masking:
        return 0, None
    start = cfg.mask_start if cfg.mask_start is not None else task.reward_mask_start
    return start, type(task).obs_dim


class AIRLDiscriminator(nn.Module):
    """g(s) and h(s) on (obs[mask_start:mask_stop] − in_shift) / in_scale (0, None: the
    whole observation). The input shift/scale buffers are the identity unless
    `set_input_normalisation` sets them (AIRLConfig.disc_input_norm)."""

    def __init__(self, obs_dim: int, hidden: Sequence[int], mask_start: int = 0,
                 mask_stop: int | None = None, *, seed: int | None = None) -> None:
        super().__init__()
        stop = obs_dim if mask_stop is None else int(mask_stop)
        if not 0 <= mask_start < stop <= obs_dim:
            raise ValueError(f"mask_start must be in [0, {stop}) and mask_stop in "
                             f"({mask_start}, {obs_dim}], got {mask_start} and {mask_stop}")
        self.mask_start, self.mask_stop = int(mask_start), stop
        width = stop - self.mask_start
        with torch.random.fork_rng():
            if seed is not None:
                torch.manual_seed(seed)
            self.g = mlp((width, *hidden, 1), nn.ReLU)
            self.h = mlp((width, *hidden, 1), nn.ReLU)
        self.register_buffer("in_shift", torch.zeros(width, dtype=torch.float64))
        self.register_buffer("in_scale", torch.ones(width, dtype=torch.float64))

    def set_input_normalisation(self, observations: np.ndarray) -> None:
        """Standardise the reward's inputs with the mean/std of `observations` (N, obs_dim),
        the expert's; a dimension that is constant there keeps scale 1."""
        x = np.asarray(observations, dtype=np.float64)[:, self.mask_start:self.mask_stop]
        std = x.std(0)
        with torch.no_grad():
            self.in_shift.copy_(torch.as_tensor(x.mean(0)))
            self.in_scale.copy_(torch.as_tensor(np.where(std > 1e-6, std, 1.0)))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):  # type: ignore[override]
        # States saved before the input normalisation existed have no shift/scale: identity.
        for name, fill in (("in_shift", 0.0), ("in_scale", 1.0)):
            state_dict.setdefault(prefix + name, torch.full_like(getattr(self, name), fill))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _inputs(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs[..., self.mask_start:self.mask_stop] - self.in_shift) / self.in_scale

    def g_value(self, obs: torch.Tensor) -> torch.Tensor:
        """Learned reward g of observations (N, obs_dim) → (N,)."""
        return self.g(self._inputs(obs)).squeeze(-1)

    def h_value(self, obs: torch.Tensor) -> torch.Tensor:
        """Shaping term h of observations (N, obs_dim) → (N,)."""
        return self.h(self._inputs(obs)).squeeze(-1)

    def f_value(self, obs: torch.Tensor, next_obs: torch.Tensor, gamma: float) -> torch.Tensor:
        """f(s, s') = g(s) + γ h(s') − h(s), (N,)."""
        return self.g_value(obs) + gamma * self.h_value(next_obs) - self.h_value(obs)


def state_reward_fn(discriminator: AIRLDiscriminator) -> Callable[[np.ndarray], np.ndarray]:
    """g as a numpy function observations (N, obs_dim) → (N,) (for reward maps)."""
    return lambda observations: _no_grad_numpy(discriminator.g_value, observations)


def _no_grad_numpy(fn: Callable[..., torch.Tensor], *arrays: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return fn(*(torch.as_tensor(np.asarray(a, dtype=np.float64)) for a in arrays)).numpy()


class AdversarialReward:
    """A discriminator trained on expert vs policy transitions alongside the generator.

    Subclasses define `_logits(obs, act, next_obs, log_pi)` (expert = positive class) and
    `_raw_rewards(batch, policy)`. The schedule follows thesis A.2: the generator gets up to
    `generator_updates_max` updates per discriminator update, ramped over
    `generator_ramp_iterations`; an update is skipped while the loss is below `disc_min_loss`.
    """

    network: nn.Module

    def __init__(self, cfg: Any, task: Task, demos: Sequence[Trajectory]) -> None:
        self.cfg = cfg
        self.task = task
        self.expert = DemoArrays.from_trajectories(demos, task.obs_dim, task.act_dim)
        self.rng = base.make_rng(cfg.seed, purpose=1)
        self.normaliser = RewardNormaliser(cfg.norm_beta if getattr(cfg, "normalise_reward", False)
                                           else 0.0)
        self.frame = rotation_frame(task) if getattr(cfg, "augment", False) else None
        self.optimiser: torch.optim.Optimizer | None = None

    def _make_optimiser(self) -> None:
        self.optimiser = torch.optim.Adam(self.network.parameters(), lr=self.cfg.disc_lr)

    # ------------------------------------------------------------ to implement
    def _logits(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor,
                log_pi: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _raw_rewards(self, batch: EpisodeBatch, policy: GaussianMLPPolicy) -> np.ndarray:
        raise NotImplementedError

    # ------------------------------------------------------------ schedule
    def generator_updates(self, iteration: int) -> int:
        """Generator updates per discriminator update at this iteration (1 → max)."""
        top = getattr(self.cfg, "generator_updates_max", 1)
        if top <= 1:
            return 1
        ramp = min(iteration / self.cfg.generator_ramp_iterations, 1.0)
        return 1 + math.floor((top - 1) * ramp)

    def log_std_scale(self, iteration: int) -> float:
        """Thesis eq. 4.8-4.9: log σ ← log σ · (1 + 0.95^i · T) at sampling time."""
        temp = getattr(self.cfg, "exploration_temperature", 0.0)
        return 1.0 + (self.cfg.temperature_decay ** iteration) * temp if temp else 1.0

    # ------------------------------------------------------------ minibatches
    def _minibatch(self, batch: EpisodeBatch, policy: GaussianMLPPolicy
                   ) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits (2B,), labels (2B,)): B expert then B policy transitions."""
        cfg, rng, expert = self.cfg, self.rng, self.expert
        size = cfg.disc_batch_size
        ei = rng.integers(0, len(expert), size)
        pi = rng.integers(0, batch.size, size)
        obs = np.concatenate([expert.observations[ei], batch.flat("observations")[pi]])
        act = np.concatenate([expert.actions[ei], batch.flat("actions")[pi]])
        nxt = np.concatenate([expert.next_observations[ei], batch.flat("next_observations")[pi]])
        if getattr(cfg, "noise_samples", False) and cfg.noise_fraction > 0:
            # Off-manifold negatives: expert states displaced by N(0, σ²) (same offset on s
            # and s'), expert actions; they teach the reward to be low away from the data.
            n = round(cfg.noise_fraction * size)
            src = rng.integers(0, len(expert), n)
            noise = rng.normal(0.0, cfg.noise_std, (n, obs.shape[1]))
            obs[size:size + n] = expert.observations[src] + noise
            nxt[size:size + n] = expert.next_observations[src] + noise
            act[size:size + n] = expert.actions[src]
        if self.frame is not None:
            # ×copies augmentation: each sample is one of the original and `copies` rotated
            # versions with equal probability (the ×5 data set, without storing it).
            copies = cfg.augment_copies
            rotate = rng.random(2 * size) < copies / (copies + 1.0)
            limit = math.radians(cfg.augment_angle_deg)
            angles = np.where(rotate, rng.uniform(-limit, limit, 2 * size), 0.0)
            obs, act = rotate_z(self.frame, obs, act, angles)
            nxt, _ = rotate_z(self.frame, nxt, None, angles)
        obs_t, act_t, nxt_t = (torch.as_tensor(a) for a in (obs, act, nxt))
        with torch.no_grad():
            log_pi = policy.log_prob(obs_t, act_t)
        logits = self._logits(obs_t, act_t, nxt_t, log_pi)
        labels = torch.cat([torch.ones(size, dtype=torch.float64),
                            torch.zeros(size, dtype=torch.float64)])
        return logits, labels

    def update(self, batch: EpisodeBatch, policy: GaussianMLPPolicy,
               iteration: int) -> dict[str, Any]:
        """Train the discriminator on this iteration's samples (if due); its metrics."""
        cfg = self.cfg
        assert self.optimiser is not None
        logits, labels = self._minibatch(batch, policy)
        with torch.no_grad():
            loss0 = float(F.binary_cross_entropy_with_logits(logits, labels))
            accuracy = float(((logits > 0).to(torch.float64) == labels).to(torch.float64).mean())
        due = iteration % self.generator_updates(iteration) == 0 and loss0 >= cfg.disc_min_loss
        losses = [loss0]
        if due:
            losses = []
            # The first update may take extra steps (disc_warmup_steps): see AIRLConfig.
            extra = getattr(cfg, "disc_warmup_steps", 0) if iteration == 0 else 0
            for _ in range(cfg.disc_steps + extra):
                logits, labels = self._minibatch(batch, policy)
                loss = F.binary_cross_entropy_with_logits(logits, labels)
                self.optimiser.zero_grad()
                loss.backward()
                self.optimiser.step()
                losses.append(float(loss.detach()))
        return {"disc_loss": float(np.mean(losses)), "disc_accuracy": accuracy,
                "disc_updated": bool(due)}

    def rewards(self, batch: EpisodeBatch, policy: GaussianMLPPolicy) -> tuple[np.ndarray, dict]:
        """(N, T) generator rewards (normalised if configured) and their metrics."""
        raw = self._raw_rewards(batch, policy)
        stats = {"learned_reward_mean": float(raw.mean()), "learned_reward_std": float(raw.std())}
        if self.normaliser.beta > 0:
            self.normaliser.update(raw)
            out = self.normaliser.normalise(raw)
        else:
            out = raw
        stats.update(norm_mu=self.normaliser.mu, norm_sigma=self.normaliser.sigma)
        return out, stats

    # ------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        assert self.optimiser is not None
        return {"network": self.network.state_dict(), "optimiser": self.optimiser.state_dict(),
                "normaliser": self.normaliser.state_dict(), "rng": base.rng_state(self.rng)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        assert self.optimiser is not None
        self.network.load_state_dict(state["network"])
        self.optimiser.load_state_dict(state["optimiser"])
        self.normaliser.load_state_dict(state["normaliser"])
        base.set_rng_state(self.rng, state["rng"])


class AIRLReward(AdversarialReward):
    """AIRL's discriminator and the generator reward chosen by `cfg.reward_source`."""

    def __init__(self, cfg: AIRLConfig, task: Task, demos: Sequence[Trajectory]) -> None:
        super().__init__(cfg, task, demos)
        start, stop = reward_inputs(cfg, task)
        self.network = AIRLDiscriminator(task.obs_dim, cfg.disc_hidden, start, stop,
                                         seed=cfg.seed + 2)
        if cfg.disc_input_norm:
            self.discriminator.set_input_normalisation(self.expert.observations)
        self._make_optimiser()

    @property
    def discriminator(self) -> AIRLDiscriminator:
        return self.network  # type: ignore[return-value]

    def _logits(self, obs, act, next_obs, log_pi):
        d = self.discriminator
        return airl_logits(d.g_value(obs), d.h_value(obs), d.h_value(next_obs), log_pi,
                           self.cfg.gamma)

    def _raw_rewards(self, batch: EpisodeBatch, policy: GaussianMLPPolicy) -> np.ndarray:
        obs, nxt = batch.flat("observations"), batch.flat("next_observations")
        source = self.cfg.reward_source
        if source == "g":
            raw = self.state_reward(nxt)
        else:
            raw = self.transition_reward(obs, nxt)
            if source == "logit":
                raw = raw - _no_grad_numpy(policy.log_prob, obs, batch.flat("actions"))
        return raw.reshape(batch.n_episodes, batch.horizon)

    # ------------------------------------------------------------ frozen use
    def state_reward(self, observations: np.ndarray) -> np.ndarray:
        """g of observations (N, obs_dim) → (N,) (reward maps, fixed-reward training)."""
        return _no_grad_numpy(self.discriminator.g_value, observations)

    def transition_reward(self, observations: np.ndarray, next_observations: np.ndarray
                          ) -> np.ndarray:
        """f(s, s') of (N, obs_dim) pairs → (N,)."""
        gamma = self.cfg.gamma
        return _no_grad_numpy(lambda o, n: self.discriminator.f_value(o, n, gamma),
                              observations, next_observations)

    def frozen_reward(self) -> Callable[[EpisodeBatch], np.ndarray]:
        """The current reward as a fixed function of a batch (thesis table 5.1): g(s') or
        f(s, s') as configured (`logit` falls back to f: it would need the new policy),
        normalised with the normaliser's current μ and σ."""
        return frozen_reward_fn(self.discriminator, self.cfg.gamma, self.cfg.reward_source,
                                self.normaliser.mu, self.normaliser.sigma)


def frozen_reward_fn(discriminator: AIRLDiscriminator, gamma: float, source: str, mu: float,
                     sigma: float) -> Callable[[EpisodeBatch], np.ndarray]:
    """A frozen copy of an AIRL reward as a function of a batch → (N, T) rewards: g(s') for
    `source` "g", else f(s, s') (`logit` needs the policy being trained, so it falls back to
    f), normalised with fixed μ and σ."""
    network = frozen_copy(discriminator)
    sigma = max(sigma, 1e-8)

    def reward(batch: EpisodeBatch) -> np.ndarray:
        nxt = batch.flat("next_observations")
        if source == "g":
            raw = _no_grad_numpy(network.g_value, nxt)
        else:
            raw = _no_grad_numpy(lambda o, n: network.f_value(o, n, gamma),
                                 batch.flat("observations"), nxt)
        return ((raw - mu) / sigma).reshape(batch.n_episodes, batch.horizon)

    return reward


def frozen_copy(network: ModuleT) -> ModuleT:
    """A deep copy of a network with gradients off (a reward that no longer learns)."""
    clone = copy.deepcopy(network)
    for p in clone.parameters():
        p.requires_grad_(False)
    return clone


def train(cfg: AIRLConfig, task: Task, demos: Sequence[Trajectory], sampler: Sampler, *,
          progress: ProgressFn | None = None, checkpoint: CheckpointFn | None = None,
          resume_from: TrainingState | None = None) -> Result:
    """AIRL with a DAPG generator on the learned reward; the result's `reward_model` is the
    `AIRLReward` (g, h, normaliser) for reward maps and fixed-reward evaluation."""
    if type(cfg) is not AIRLConfig:
        raise TypeError(f"airl.train expects an AIRLConfig, got {type(cfg).__name__}")
    if cfg.augment and task.augmentation is None:
        raise ValueError(f"AIRLConfig.augment is on but task {task.name!r} has no z-rotation "
                         "augmentation (relocate and door have one)")
    return run_policy_gradient("airl", cfg, task, demos, sampler, progress=progress,
                               checkpoint=checkpoint, resume_from=resume_from,
                               reward_factory=lambda policy: AIRLReward(cfg, task, demos))
