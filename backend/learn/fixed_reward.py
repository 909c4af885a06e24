"""A learned reward taken out of an AIRL, GAIL or GCL run and frozen, to train a fresh policy on
it from scratch (thesis 5.7, Table 5.1: is the learned reward robust, or does a new policy
find and exploit its flaws?).

`FrozenReward` holds what the reward needs and nothing else — the reward network's weights,
the source run's config (γ, reward source, masking, hidden sizes), the normaliser's μ and σ
at that iteration — so a fixed-reward run can keep its own copy (small: ~100 kB) and resume
on exactly the same reward even after the source run's checkpoint has moved on or the source
run was deleted. `run_training(..., frozen_reward=...)` trains NPG on it. Must not import
FastAPI or the store.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from backend.learn import airl, gail, gcl
from backend.learn.base import EpisodeBatch
from backend.learn.configs import AIRLConfig, GAILConfig, GCLConfig
from backend.learn.state import TrainingState
from backend.sim.tasks import Task

FORMAT = "dexstudio-frozen-reward"
VERSION = 1
#: Algorithms that leave a reward a policy can be trained on.
REWARD_ALGOS = ("airl", "gail", "gcl")


def airl_discriminator(cfg: AIRLConfig, task: Task,
                       network: Mapping[str, torch.Tensor]) -> airl.AIRLDiscriminator:
    """AIRL's g/h networks for `task` with the given weights (masking as `cfg` says)."""
    disc = airl.AIRLDiscriminator(task.obs_dim, cfg.disc_hidden, *airl.reward_inputs(cfg, task))
    disc.load_state_dict(dict(network))
    return disc


@dataclass(frozen=True)
class FrozenReward:
    """The learned reward of one run at one iteration."""

    algo: str  # airl | gail | gcl
    task: str
    config: dict[str, Any]  # the source run's algorithm config (`to_dict()`)
    iteration: int  # the source run's iteration the reward is from
    network: dict[str, torch.Tensor]  # the reward network's state dict
    mu: float  # reward normaliser at that iteration (0 and 1: none)
    sigma: float

    @classmethod
    def from_state(cls, state: TrainingState) -> FrozenReward:
        """The reward in a training state (an AIRL or GAIL checkpoint)."""
        if state.algo not in REWARD_ALGOS:
            raise ValueError(f"a {state.algo} run learns no reward; train from scratch on the "
                             f"reward of an {' or '.join(a.upper() for a in REWARD_ALGOS)} run")
        model = state.parts.get("reward_model")
        if not model or "network" not in model:
            raise ValueError(f"the {state.algo} state at iteration {state.iteration} holds no "
                             "reward network")
        normaliser = model.get("normaliser") or {}
        return cls(algo=state.algo, task=state.task, config=dict(state.config),
                   iteration=int(state.iteration),
                   network={k: v.detach().clone() for k, v in model["network"].items()},
                   mu=float(normaliser.get("mu", 0.0)), sigma=float(normaliser.get("sigma", 1.0)))

    @classmethod
    def load(cls, kind: str, data: bytes) -> FrozenReward:
        """From a stored artifact: a run's `checkpoint` (a training state) or the
        `reward_model` written at each checkpoint (this type's bytes)."""
        if kind == "checkpoint":
            return cls.from_state(TrainingState.from_bytes(data))
        if kind == "reward_model":
            return cls.from_bytes(data)
        raise ValueError(f"cannot read a learned reward from a {kind!r} artifact")

    # ------------------------------------------------------------------ bytes
    def to_bytes(self) -> bytes:
        buffer = io.BytesIO()
        torch.save({"format": FORMAT, "version": VERSION, **asdict(self)}, buffer)
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> FrozenReward:
        # weights_only: torch's restricted unpickler (tensors, containers, primitives only).
        values = torch.load(io.BytesIO(data), weights_only=True)
        if not isinstance(values, dict) or values.get("format") != FORMAT:
            raise ValueError(f"not a DexStudio frozen reward (no 'format': {FORMAT!r})")
        if values.get("version") != VERSION:
            raise ValueError(f"frozen reward version {values.get('version')!r} is not one this "
                             f"DexStudio reads ({VERSION})")
        values = {k: v for k, v in values.items() if k not in ("format", "version")}
        return cls(**values)

    # ------------------------------------------------------------------ use
    def describe(self) -> str:
        """What the reward is, in words (shown on the run page)."""
        if self.algo == "gail":
            return f"GAIL's −log(1 − D(s, a)) at iteration {self.iteration}"
        if self.algo == "gcl":
            masked = " (masked)" if GCLConfig.from_dict(self.config).state_masking else ""
            return f"GCL's −c(s′), the learned state cost, at iteration {self.iteration}{masked}"
        cfg = AIRLConfig.from_dict(self.config)
        what = {"g": "g(s′), the state-only reward",
                "f": "f(s, s′) = g(s) + γh(s′) − h(s)",
                "logit": "f(s, s′) (its `logit` source needs the trained policy)"}[cfg.reward_source]
        extras = [name for name, on in (("masked", cfg.state_masking),
                                        ("normalised", cfg.normalise_reward)) if on]
        return (f"AIRL's {what} at iteration {self.iteration}"
                + (f" ({', '.join(extras)})" if extras else ""))

    def summary(self) -> dict[str, Any]:
        return {"algo": self.algo, "source_task": self.task, "iteration": self.iteration,
                "reward": self.describe(), "norm_mu": self.mu, "norm_sigma": self.sigma}

    def reward_fn(self, task: Task) -> Callable[[EpisodeBatch], np.ndarray]:
        """The frozen reward as a function of a batch → (N, T), for NPG on `task`."""
        if task.name != self.task:
            raise ValueError(f"the reward was learned on {self.task!r}; it cannot train a "
                             f"policy on {task.name!r}")
        if self.algo == "gail":
            cfg = GAILConfig.from_dict(self.config)
            network = gail.GAILDiscriminator(task.obs_dim, task.act_dim, cfg.disc_hidden)
            network.load_state_dict(self.network)
            return gail.frozen_reward_fn(network, self.mu, self.sigma)
        if self.algo == "gcl":
            cost = gcl.cost_network(GCLConfig.from_dict(self.config), task, self.network)
            return gcl.frozen_reward_fn(cost, self.mu, self.sigma)
        cfg = AIRLConfig.from_dict(self.config)
        return airl.frozen_reward_fn(airl_discriminator(cfg, task, self.network), cfg.gamma,
                                     cfg.reward_source, self.mu, self.sigma)
