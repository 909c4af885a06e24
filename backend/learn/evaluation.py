"""Policy evaluation: success rate and true return over N episodes from fixed seeded initial
states, with the mean action (deterministic) and with sampled actions.

The initial states of episode i come from the sampler's seeding scheme (`SeedSequence([seed,
i])`), so the same seed gives the same states in every sampler and for both modes.
`evaluation_video` draws the first episodes of such an evaluation (mean action) into a video.
Must not import FastAPI or the store.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from backend.learn.networks import GaussianMLPPolicy
from backend.sim.render import RenderOptions, render_video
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


#: Initial-state seed of final evaluations (`dexstudio policies evaluate`, the benchmarks):
#: states no training run evaluates on during training (those use eval_seed, 1000000).
FINAL_EVAL_SEED = 7_777_777


def history_summary(history: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """What a run's per-iteration evaluations (its config's `eval_episodes`, mean action) say:
    the first iteration at >= 90 % success, and the best success and where."""
    rated = [h for h in history if h.get("success_rate") is not None]
    first90 = next((int(h["iteration"]) for h in rated if h["success_rate"] >= 0.9), None)
    best = max(rated, key=lambda h: h["success_rate"], default=None)
    return {"first_iteration_at_90": first90,
            "best_success": None if best is None else best["success_rate"],
            "best_at": None if best is None else int(best["iteration"]),
            "last_success": rated[-1]["success_rate"] if rated else None}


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


def evaluation_video(policy: GaussianMLPPolicy | BatchPolicy, task: Task, sampler: Sampler,
                     path: str | Path, episodes: int, *, seed: int = 0,
                     options: RenderOptions = RenderOptions()) -> dict[str, Any]:
    """Roll out `episodes` evaluation episodes with the mean action from the seeded initial
    states (the first episodes `evaluate` with this seed runs) and draw them one after
    another into a video at `path`, each captioned with its number, success and return.
    Returns the video's description (frames, fps, size, camera) with `successes`,
    `returns` and `seed`."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    trajs = sampler.sample(_batch_policy(policy), episodes, seed=seed, deterministic=True,
                           record_state=True)
    successes = [bool(task.episode_success(t.goal_achieved)) for t in trajs]
    returns = [t.score for t in trajs]
    # OpenCV's Hershey fonts draw ASCII only.
    captions = [f"episode {i + 1}/{episodes}  {'success' if ok else 'no success'}  "
                f"return {score:.0f}" for i, (ok, score) in enumerate(zip(successes, returns,
                                                                           strict=True))]
    info = render_video(task, trajs, path, options, captions=captions)
    # The states are the rollout's own: "recorded" (render_video's word for a demo's stored
    # states) would say this was a recording.
    return {**info.to_dict(), "sources": ["policy rollout"] * len(trajs),
            "successes": successes, "returns": returns, "seed": seed}
