"""DAPG (Rajeswaran et al. 2018): behaviour-cloning pre-training, then NPG whose gradient is
augmented by the demonstrations, g = Σ_π ∇log π·A + Σ_D ∇log π·w with w = λ0·λ1^k (·max A in
the paper's form, constant against unit-std advantages in the released code).

As in mjrl, DAPG is NPG with one change: the loop in `npg.run_policy_gradient` adds the demo
term when given a DAPGConfig. Must not import FastAPI or the store.
"""

from __future__ import annotations

from collections.abc import Sequence

from backend.core.trajectory import Trajectory
from backend.learn.base import CheckpointFn, ProgressFn, Result
from backend.learn.configs import DAPGConfig
from backend.learn.npg import run_policy_gradient
from backend.learn.state import TrainingState
from backend.sim.sampler import Sampler
from backend.sim.tasks import Task


def train(cfg: DAPGConfig, task: Task, demos: Sequence[Trajectory], sampler: Sampler, *,
          progress: ProgressFn | None = None, checkpoint: CheckpointFn | None = None,
          resume_from: TrainingState | None = None) -> Result:
    """DAPG on the task's (engineered) reward with the given demonstrations."""
    if type(cfg) is not DAPGConfig:
        raise TypeError(f"dapg.train expects a DAPGConfig, got {type(cfg).__name__}")
    return run_policy_gradient("dapg", cfg, task, demos, sampler, progress=progress,
                               checkpoint=checkpoint, resume_from=resume_from)
