"""What the learners share: the per-iteration metric record, the result type (the checkpoint
state is `backend.learn.state.TrainingState`), the batch of sampled episodes as arrays, RNG state helpers and seeding.

Must not import FastAPI or the store.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from backend.core.trajectory import Trajectory
from backend.learn.state import TrainingState

#: Keys of the dict passed to `progress` once per iteration (None where not applicable).
METRIC_KEYS = (
    "iteration",  # completed iterations (1-based)
    "success_rate",  # deterministic evaluation from fixed initial states (or training samples)
    "train_success_rate",  # success of the sampled (stochastic) training episodes
    "return_mean", "return_min", "return_max",  # true (task) reward of the training episodes
    "eval_return_mean",  # true return of the deterministic evaluation episodes
    "learned_reward_mean", "learned_reward_std",  # IRL reward before normalisation
    "disc_loss", "disc_accuracy", "disc_updated",  # discriminator (AIRL, GAIL)
    # ... per class, on the iteration's fresh samples (why it wins): accuracy, mean D, and the
    # policy's mean log π of each class's actions
    "disc_expert_accuracy", "disc_policy_accuracy", "disc_expert_d", "disc_policy_d",
    "expert_log_pi", "policy_log_pi",
    "reward_true_corr",  # Pearson r of learned and true reward on the batch (diagnostic only)
    "rank_accuracy",  # AIRL progress ranking: pairs of demo states g orders right
    "cost_demo_mean", "cost_sample_mean",  # GCL: mean cost c(s) on demo and policy states
    "cost_lcr", "cost_mono",  # GCL regularisers (the paper's lcr and mono), when on
    "norm_mu", "norm_sigma",  # reward normaliser state (thesis eq. 4.6)
    "entropy", "log_std_mean",  # policy
    "kl", "step_alpha", "demo_weight", "vf_loss", "bc_loss",  # update statistics
    "samples",  # environment steps of training episodes so far
    "wall_time_s",  # seconds of training so far (carried over a resume)
)

ProgressFn = Callable[[dict[str, Any]], None]
CheckpointFn = Callable[[TrainingState], None]


def empty_metrics(iteration: int) -> dict[str, Any]:
    """A metric record with every key present (None) and the iteration set."""
    record: dict[str, Any] = dict.fromkeys(METRIC_KEYS)
    record["iteration"] = iteration
    return record


@dataclass
class Result:
    """What a training run returns."""

    algo: str
    config: Any
    policy: Any  # GaussianMLPPolicy
    history: list[dict[str, Any]]
    state: TrainingState  # the final checkpoint state (resumable)
    reward_model: Any | None = None  # AIRL / GAIL discriminator (frozen copy usable as reward)
    initial_metrics: dict[str, Any] | None = None  # after BC pre-training, before the first update
    final: dict[str, Any] = field(default_factory=dict)
    best: dict[str, Any] | None = None  # {"iteration", "success_rate", "policy"}: best evaluation

    def __post_init__(self) -> None:
        if not self.final and self.history:
            self.final = dict(self.history[-1])


class BestTracker:
    """The policy parameters at the best evaluation so far (kept across resumes)."""

    def __init__(self, saved: dict[str, Any] | None = None) -> None:
        self.best = saved

    def update(self, iteration: int, success_rate: float | None, policy: torch.nn.Module) -> None:
        if success_rate is None:
            return
        if self.best is None or success_rate > self.best["success_rate"]:
            self.best = {"iteration": int(iteration), "success_rate": float(success_rate),
                         "policy": detached_copy(policy.state_dict())}


def correlation(a: np.ndarray, b: np.ndarray) -> float | None:
    """Pearson correlation of two equally shaped arrays (flattened); None if either is
    constant (no defined correlation, and no NaN in a metric record)."""
    x, y = np.ravel(a).astype(np.float64), np.ravel(b).astype(np.float64)
    x, y = x - x.mean(), y - y.mean()
    scale = float(np.sqrt((x * x).sum() * (y * y).sum()))
    return float((x * y).sum() / scale) if scale > 1e-12 else None


def is_checkpoint(iteration: int, every: int, last: int) -> bool:
    """Whether training checkpoints after `iteration` (1-based): every `every` iterations
    (or epochs) and after the last. The worker keeps an AIRL/GAIL run's learned reward at each,
    so this is also where a fixed-reward run can take one from."""
    return iteration % every == 0 or iteration == last


def iteration_seed(seed: int, iteration: int) -> int:
    """The sampler seed of training iteration `iteration` (independent streams per iteration)."""
    return int(np.random.SeedSequence([int(seed), int(iteration), 0x5A11]).generate_state(1)[0])


def make_rng(seed: int, purpose: int = 0) -> np.random.Generator:
    """The learner's own numpy generator (minibatches, augmentation angles, noise samples)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), 0xD3C, int(purpose)]))


def rng_state(rng: np.random.Generator) -> dict[str, Any]:
    return copy.deepcopy(rng.bit_generator.state)


def set_rng_state(rng: np.random.Generator, state: dict[str, Any]) -> None:
    rng.bit_generator.state = copy.deepcopy(state)


def detached_copy(obj: Any) -> Any:
    """Deep copy of a (nested) state with tensors cloned, so a stored checkpoint does not
    change when training goes on."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().clone()
    if isinstance(obj, dict):
        return {k: detached_copy(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(detached_copy(v) for v in obj)
    return copy.deepcopy(obj)



@dataclass
class EpisodeBatch:
    """Equal-length sampled episodes as stacked arrays (N episodes × T steps)."""

    observations: np.ndarray  # (N, T, obs_dim)
    actions: np.ndarray  # (N, T, act_dim)
    next_observations: np.ndarray  # (N, T, obs_dim)
    rewards: np.ndarray  # (N, T) true task reward
    goals: np.ndarray  # (N, T) bool

    @classmethod
    def from_trajectories(cls, trajectories: Sequence[Trajectory]) -> EpisodeBatch:
        lengths = {t.length for t in trajectories}
        if len(lengths) != 1:
            raise ValueError(f"sampled episodes must have one length, got {sorted(lengths)}")
        return cls(
            observations=np.stack([t.observations for t in trajectories]),
            actions=np.stack([t.actions for t in trajectories]),
            next_observations=np.stack([t.next_observations() for t in trajectories]),
            rewards=np.stack([t.rewards for t in trajectories]),
            goals=np.stack([t.goal_achieved if t.goal_achieved is not None
                            else np.zeros(t.length, bool) for t in trajectories]))

    @property
    def n_episodes(self) -> int:
        return int(self.observations.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.observations.shape[1])

    @property
    def size(self) -> int:
        return self.n_episodes * self.horizon

    def flat(self, name: str) -> np.ndarray:
        """(N·T, ...) view of one of the arrays."""
        value = getattr(self, name)
        return value.reshape(self.size, *value.shape[2:])

    def timesteps(self) -> np.ndarray:
        """(N, T) step index of every sample."""
        return np.broadcast_to(np.arange(self.horizon), (self.n_episodes, self.horizon))


@dataclass
class DemoArrays:
    """Demonstrations flattened to transitions (variable-length episodes concatenated)."""

    observations: np.ndarray  # (M, obs_dim)
    actions: np.ndarray  # (M, act_dim)
    next_observations: np.ndarray  # (M, obs_dim)

    @classmethod
    def from_trajectories(cls, demos: Sequence[Trajectory], obs_dim: int,
                          act_dim: int) -> DemoArrays:
        if not demos:
            raise ValueError("no demonstrations given (this algorithm learns from demonstrations)")
        for i, d in enumerate(demos):
            if d.obs_dim != obs_dim or d.act_dim != act_dim:
                raise ValueError(f"demonstration {i} has obs/act dims {d.obs_dim}/{d.act_dim}, "
                                 f"the task needs {obs_dim}/{act_dim}")
        return cls(observations=np.concatenate([d.observations for d in demos]),
                   actions=np.concatenate([d.actions for d in demos]),
                   next_observations=np.concatenate([d.next_observations() for d in demos]))

    def __len__(self) -> int:
        return int(self.observations.shape[0])
