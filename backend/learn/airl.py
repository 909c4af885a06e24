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


def ranked_demos(task: Task, demos: Sequence[Trajectory], *, min_length: int = 2
                 ) -> list[np.ndarray]:
    """Observations (T, obs_dim) of the demos whose order of states is progress: the
    successful ones (the task's episode rule on their goal flags) of at least `min_length`
    steps; demos without goal flags (DAPG pickles) count as successful. Raises ValueError if
    none is."""
    chosen = [d.observations for d in demos if d.length >= min_length
              and (d.goal_achieved is None or task.episode_success(d.goal_achieved))]
    if not chosen:
        raise ValueError(f"AIRLConfig.progress_ranking needs a successful demo; none of the "
                         f"{len(demos)} given succeeded")
    return chosen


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
        self._inputs: tuple[torch.Tensor, ...] | None = None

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
    def _minibatch(self, batch: EpisodeBatch, policy: GaussianMLPPolicy, *,
                   keep_inputs: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(logits (2B,), labels (2B,), log π(a|s) (2B,)): B expert then B policy
        transitions (with `keep_inputs`, kept for `_gradient_penalty`)."""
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
        self._inputs = (obs_t, act_t, nxt_t) if keep_inputs else None
        return logits, labels, log_pi

    def _gradient_penalty(self) -> torch.Tensor:
        """E‖∇ logit‖² at random interpolates of the last minibatch's expert and policy
        inputs (zero-centred, as Mescheder et al. 2018 and DAC's on interpolates): a
        discriminator kept smooth between the two distributions, where the generator is, so
        the reward has a slope there instead of a cliff. The π term of AIRL's logit does not
        depend on the discriminator and is left out."""
        assert self._inputs is not None
        obs, act, nxt = self._inputs
        size = obs.shape[0] // 2
        eps = torch.as_tensor(self.rng.random((size, 1)))
        mix = [(eps * x[:size] + (1.0 - eps) * x[size:]).detach().requires_grad_(True)
               for x in (obs, act, nxt)]
        out = self._logits(*mix, torch.zeros(size, dtype=torch.float64))
        grads = torch.autograd.grad(out.sum(), mix, create_graph=True, allow_unused=True)
        scale = self._state_input_scale()
        if scale is not None:  # the slope in the networks' own (standardised) inputs
            grads = (grads[0] * scale, grads[1], grads[2] * scale)
        return sum((g * g).sum(-1) for g in grads if g is not None).mean()

    def extra_loss(self) -> tuple[torch.Tensor | None, dict[str, float]]:
        """A further term of the discriminator's loss and its metrics (None: none)."""
        return None, {}

    def _state_input_scale(self) -> torch.Tensor | None:
        """Per observation dimension, the std the networks divide it by (None: they see raw
        observations), so that the penalty does not depend on the state's units."""
        return None

    @staticmethod
    def class_metrics(logits: torch.Tensor, labels: torch.Tensor,
                      log_pi: torch.Tensor | None) -> dict[str, float]:
        """Why a discriminator wins, per class (expert = label 1, policy = 0): its accuracy
        and mean D on each, and the policy's mean log π(a|s) of each class's actions (AIRL's
        D = e^f / (e^f + π) can separate the classes through π alone)."""
        with torch.no_grad():
            d = torch.sigmoid(logits)
            expert, other = labels > 0.5, labels < 0.5
            out = {"disc_expert_accuracy": float((d[expert] > 0.5).double().mean()),
                   "disc_policy_accuracy": float((d[other] < 0.5).double().mean()),
                   "disc_expert_d": float(d[expert].mean()),
                   "disc_policy_d": float(d[other].mean())}
            if log_pi is not None:
                out.update(expert_log_pi=float(log_pi[expert].mean()),
                           policy_log_pi=float(log_pi[other].mean()))
        return out

    def update(self, batch: EpisodeBatch, policy: GaussianMLPPolicy,
               iteration: int) -> dict[str, Any]:
        """Train the discriminator on this iteration's samples (if due); its metrics."""
        cfg = self.cfg
        assert self.optimiser is not None
        logits, labels, log_pi = self._minibatch(batch, policy)
        with torch.no_grad():
            loss0 = float(F.binary_cross_entropy_with_logits(logits, labels))
            accuracy = float(((logits > 0).to(torch.float64) == labels).to(torch.float64).mean())
        # Measured on this iteration's fresh samples, before the discriminator trains on them.
        per_class = self.class_metrics(logits, labels, log_pi)
        due = iteration % self.generator_updates(iteration) == 0 and loss0 >= cfg.disc_min_loss
        losses = [loss0]
        if due:
            losses = []
            # The first update may take extra steps (disc_warmup_steps): see AIRLConfig.
            extra = getattr(cfg, "disc_warmup_steps", 0) if iteration == 0 else 0
            penalty_weight = getattr(cfg, "disc_grad_penalty", 0.0)
            for _ in range(cfg.disc_steps + extra):
                logits, labels, _ = self._minibatch(batch, policy, keep_inputs=penalty_weight > 0)
                loss = F.binary_cross_entropy_with_logits(logits, labels)
                if penalty_weight > 0:
                    loss = loss + penalty_weight * self._gradient_penalty()
                extra, extra_metrics = self.extra_loss()
                if extra is not None:
                    loss = loss + extra
                    per_class.update(extra_metrics)
                self.optimiser.zero_grad()
                loss.backward()
                self.optimiser.step()
                losses.append(float(loss.detach()))
        return {"disc_loss": float(np.mean(losses)), "disc_accuracy": accuracy,
                "disc_updated": bool(due), **per_class}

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
        self.ranked = (ranked_demos(task, demos, min_length=cfg.progress_min_gap + 1)
                       if cfg.progress_ranking > 0 else [])

    def extra_loss(self) -> tuple[torch.Tensor | None, dict[str, float]]:
        """The progress ranking (AIRLConfig.progress_ranking): Bradley–Terry loss that g of a
        later state of a successful demo exceeds g of an earlier one, −log σ(g(s_t2) −
        g(s_t1)) for t2 ≥ t1 + progress_min_gap (T-REX's loss on orderings the demos give
        for free). Trains g where the discriminator alone leaves it flat: along the way from
        the start to the goal, where a policy far from the demos is."""
        if not self.ranked:
            return None, {}
        cfg, rng = self.cfg, self.rng
        lengths = np.array([len(o) for o in self.ranked], dtype=np.float64)
        which = rng.choice(len(self.ranked), cfg.disc_batch_size, p=lengths / lengths.sum())
        early, late = [], []
        for i in which:
            n = len(self.ranked[i])
            t1 = int(rng.integers(0, n - cfg.progress_min_gap))
            t2 = int(rng.integers(t1 + cfg.progress_min_gap, n))
            early.append(self.ranked[i][t1])
            late.append(self.ranked[i][t2])
        d = self.discriminator
        margin = (d.g_value(torch.as_tensor(np.stack(late)))
                  - d.g_value(torch.as_tensor(np.stack(early))))
        accuracy = float((margin.detach() > 0).double().mean())
        return cfg.progress_ranking * F.softplus(-margin).mean(), {"rank_accuracy": accuracy}

    @property
    def discriminator(self) -> AIRLDiscriminator:
        return self.network  # type: ignore[return-value]

    def _state_input_scale(self) -> torch.Tensor:
        d = self.discriminator
        scale = torch.zeros(self.task.obs_dim, dtype=torch.float64)
        scale[d.mask_start:d.mask_stop] = d.in_scale
        return scale

    def _logits(self, obs, act, next_obs, log_pi):
        d = self.discriminator
        if self.cfg.disc_policy_term == "none":
            log_pi = torch.zeros_like(log_pi)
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
