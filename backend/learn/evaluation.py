"""Policy evaluation: success rate and true return over N episodes from fixed seeded initial
states, with the mean action (deterministic) and with sampled actions.

The initial states of episode i come from the sampler's seeding scheme (`SeedSequence([seed,
i])`), so the same seed gives the same states in every sampler and for both modes.
Must not import FastAPI or the store.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from backend.learn.networks import GaussianMLPPolicy
from backend.sim.sampler import BatchPolicy, Sampler
from backend.sim.tasks import Task


@dataclass
class EvalResult:
    """Outcome of one evaluation."""

    success_rate: float
    return_mean: float
    return_std: float
    episodes: int
    deterministic: bool
    successes: list[bool]

    def to_dict(self) -> dict:
        return asdict(self)


def _batch_policy(policy: GaussianMLPPolicy | BatchPolicy) -> BatchPolicy:
    return policy.snapshot() if isinstance(policy, GaussianMLPPolicy) else policy


def evaluate(policy: GaussianMLPPolicy | BatchPolicy, task: Task, sampler: Sampler,
             episodes: int, *, seed: int = 0, deterministic: bool = True) -> EvalResult:
    """Run `episodes` episodes from the seeded initial states and apply the task's episode
    success rule. `deterministic` uses the mean action, else actions are sampled."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    trajs = sampler.sample(_batch_policy(policy), episodes, seed=seed,
                           deterministic=deterministic, record_state=False)
    successes = [bool(task.episode_success(t.goal_achieved)) for t in trajs]
    returns = np.array([t.score for t in trajs])
    return EvalResult(success_rate=float(np.mean(successes)), return_mean=float(returns.mean()),
                      return_std=float(returns.std()), episodes=episodes,
                      deterministic=deterministic, successes=successes)


def evaluate_both(policy: GaussianMLPPolicy | BatchPolicy, task: Task, sampler: Sampler,
                  episodes: int, *, seed: int = 0) -> dict[str, float]:
    """Deterministic and sampled evaluation from the same initial states, as one flat dict:
    success_rate / return_mean (mean action) and success_rate_sampled / return_mean_sampled."""
    det = evaluate(policy, task, sampler, episodes, seed=seed, deterministic=True)
    sto = evaluate(policy, task, sampler, episodes, seed=seed, deterministic=False)
    return {"success_rate": det.success_rate, "return_mean": det.return_mean,
            "success_rate_sampled": sto.success_rate, "return_mean_sampled": sto.return_mean,
            "episodes": episodes, "seed": seed}
