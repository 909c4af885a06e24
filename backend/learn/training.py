"""One entry point for every algorithm, resuming from a stored state, and the fixed-reward
evaluation of a learned reward (thesis table 5.1).

`run_training(algo, cfg, task, demos, sampler, progress=…, checkpoint=…, resume_from=…)`
dispatches to `<algo>.train`. `progress(metrics)` is called once per iteration with the keys
of `base.METRIC_KEYS`; `checkpoint(state)` every `cfg.checkpoint_every` iterations and after
the last, with a `TrainingState` (backend/learn/state.py: its bytes and files) from which
`resume_from=state` continues with the same subsequent metrics as an uninterrupted run.
`frozen_reward=FrozenReward` (backend/learn/fixed_reward.py) makes an NPG run train on a
learned reward frozen from an AIRL/GAIL run instead of the task's (thesis 5.7).
Must not import FastAPI or the store.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from backend.core import figures
from backend.core.trajectory import Trajectory
from backend.learn import airl, bc, dapg, gail, gcl, npg
from backend.learn.base import METRIC_KEYS, CheckpointFn, EpisodeBatch, ProgressFn, Result
from backend.learn.configs import (
    ALGORITHMS,
    AIRLConfig,
    GCLConfig,
    NPGConfig,
    _Config,
    config_class,
)
from backend.learn.fixed_reward import FrozenReward, airl_discriminator
from backend.learn.networks import GaussianMLPPolicy
from backend.learn.state import TrainingState
from backend.sim.sampler import Sampler
from backend.sim.tasks import Task

__all__ = ["ALGORITHMS", "METRIC_KEYS", "FrozenReward", "Result", "TrainingState",
           "config_from_state",
           "discriminator_from_state", "fixed_reward_evaluation", "policy_from_state",
           "run_training", "state_reward_from_state"]

_TRAINERS: dict[str, Callable[..., Result]] = {
    "bc": bc.train, "npg": npg.train, "dapg": dapg.train, "airl": airl.train, "gail": gail.train,
    "gcl": gcl.train}


def run_training(algo: str, cfg: _Config, task: Task, demos: Sequence[Trajectory],
                 sampler: Sampler, *, progress: ProgressFn | None = None,
                 checkpoint: CheckpointFn | None = None,
                 resume_from: TrainingState | Mapping[str, Any] | None = None,
                 frozen_reward: FrozenReward | None = None) -> Result:
    """Train `algo` (bc, npg, dapg, airl, gail, gcl) with its config on `task`; `resume_from` may
    also be a stored state dict (`TrainingState.to_dict()`); `frozen_reward`: NPG from scratch
    on that learned reward instead of the task's (the true return is still what the curves
    report)."""
    if algo not in _TRAINERS:
        raise ValueError(f"unknown algorithm {algo!r}; expected one of {', '.join(ALGORITHMS)}")
    expected = config_class(algo)
    if type(cfg) is not expected:
        raise TypeError(f"algorithm {algo!r} needs a {expected.__name__}, got {type(cfg).__name__}")
    resume = None if resume_from is None else TrainingState.coerce(resume_from)
    if frozen_reward is not None:
        if algo != "npg":
            raise ValueError(f"a frozen learned reward trains NPG from scratch, not {algo!r}")
        assert isinstance(cfg, NPGConfig)
        return npg.run_policy_gradient("npg", cfg, task, demos, sampler, progress=progress,
                                       checkpoint=checkpoint, resume_from=resume,
                                       frozen_reward=frozen_reward.reward_fn(task))
    return _TRAINERS[algo](cfg, task, demos, sampler, progress=progress, checkpoint=checkpoint,
                           resume_from=resume)


def config_from_state(state: TrainingState | Mapping[str, Any]) -> tuple[str, _Config]:
    """(algo, config) stored in a training state (to resume it)."""
    state = TrainingState.coerce(state)
    return state.algo, state.algo_config()


def policy_from_state(state: TrainingState | Mapping[str, Any]) -> GaussianMLPPolicy:
    """The policy stored in a training state (checkpoint), ready to evaluate or export."""
    return TrainingState.coerce(state).policy_module()


def discriminator_from_state(state: TrainingState | Mapping[str, Any],
                             task: Task) -> airl.AIRLDiscriminator | None:
    """AIRL's g/h networks from a training state (None for other algorithms): what reward
    maps need (`reward_maps.reward_map_xy(disc_reward(...), ...)`)."""
    state = TrainingState.coerce(state)
    reward_model = state.parts.get("reward_model")
    if state.algo != "airl" or reward_model is None:
        return None
    cfg = state.algo_config()
    assert isinstance(cfg, AIRLConfig)
    return airl_discriminator(cfg, task, reward_model["network"])


def state_reward_from_state(state: TrainingState | Mapping[str, Any],
                            task: Task) -> Callable[[np.ndarray], np.ndarray] | None:
    """The learned reward of the state alone, observations (N, obs_dim) → (N,): AIRL's g(s),
    GCL's −c(s); None for algorithms without one (what reward maps draw)."""
    state = TrainingState.coerce(state)
    model = state.parts.get("reward_model")
    if model is None:
        return None
    if state.algo == "airl":
        disc = discriminator_from_state(state, task)
        return None if disc is None else airl.state_reward_fn(disc)
    if state.algo == "gcl":
        cfg = state.algo_config()
        assert isinstance(cfg, GCLConfig)
        return gcl.state_reward_fn(gcl.cost_network(cfg, task, model["network"]))
    return None


def fixed_reward_evaluation(reward: airl.AIRLReward | Callable[[EpisodeBatch], np.ndarray],
                            task: Task, sampler: Sampler, cfg: NPGConfig | None = None, *,
                            demos: Sequence[Trajectory] = (),
                            progress: ProgressFn | None = None) -> dict[str, Any]:
    """Thesis table 5.1: train a fresh policy (NPG from scratch by default, 10 iterations)
    on a frozen learned reward and report the true (task) return it reaches.

    Returns `table_5_1_figure` (the mean over the iterations of each batch's best true
    return, the thesis's figure: `figures.fixed_reward_figure`), `true_return_max` (the best
    mean true return over the iterations: `figures.best_mean_return`), `true_return_last`,
    `success_max`, and the per-iteration curves.
    """
    cfg = cfg or NPGConfig(iterations=10)
    frozen = reward.frozen_reward() if isinstance(reward, airl.AIRLReward) else reward
    result = npg.run_policy_gradient(f"fixed-reward-{cfg.ALGO}", cfg, task, demos, sampler,
                                     progress=progress, frozen_reward=frozen)
    returns = [m["return_mean"] for m in result.history]
    success = [m["success_rate"] for m in result.history]
    return {"table_5_1_figure": figures.fixed_reward_figure(result.history),
            "true_return_max": figures.best_mean_return(result.history),
            "true_return_last": float(returns[-1]),
            "success_max": float(np.max(success)), "true_return_curve": returns,
            "best_return_curve": [m["return_max"] for m in result.history],
            "success_curve": success,
            "learned_return_curve": [m["learned_reward_mean"] * task.config.horizon
                                     for m in result.history],
            "iterations": cfg.iterations}
