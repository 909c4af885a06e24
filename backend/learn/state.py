"""A training run's resumable state, typed: what a checkpoint holds and the one way to turn it
into bytes or a file and back.

Every learner builds a `TrainingState` at its checkpoints and accepts one as `resume_from`;
the workers store `to_bytes()` as the run's checkpoint artifact, `dexstudio train` writes
`save(path)`, and anything that reads a checkpoint (resume, artifacts, reward maps in the
studio) goes through `from_bytes` / `load`, which use torch's restricted unpickler
(`weights_only=True`: tensors, containers and primitives only).

The stored layout is the flat dict DexStudio has written since its first checkpoints
(`format`, `version`, the common fields and the algorithm's own parts side by side), so
checkpoints from before this type existed load unchanged. Must not import FastAPI or the store.
"""

from __future__ import annotations

import io
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import torch

from backend.learn.configs import ALGORITHMS, _Config, config_class
from backend.learn.networks import GaussianMLPPolicy

STATE_FORMAT = "dexstudio-train-state"
STATE_VERSION = 1

#: The algorithm-specific parts a state of each algorithm carries beside the common fields.
PARTS: dict[str, tuple[str, ...]] = {
    "bc": ("optimiser",),
    "npg": ("value", "value_optim", "reward_model"),
    "dapg": ("value", "value_optim", "reward_model"),
    "airl": ("value", "value_optim", "reward_model"),
    "gail": ("value", "value_optim", "reward_model"),
    "gcl": ("value", "value_optim", "reward_model"),
}


@dataclass
class TrainingState:
    """Everything a run needs to continue exactly where it stopped."""

    algo: str
    task: str
    config: dict[str, Any]  # the algorithm config's `to_dict()`
    iteration: int  # completed iterations (BC: epochs)
    samples: int  # environment steps of training episodes so far
    wall_time_s: float  # training seconds so far (carried over a resume)
    policy: dict[str, torch.Tensor]  # GaussianMLPPolicy.state_dict()
    numpy_rng: dict[str, Any]
    torch_rng: torch.Tensor
    history: list[dict[str, Any]] = field(default_factory=list)  # one metric record per iteration
    best: dict[str, Any] | None = None  # {"iteration", "success_rate", "policy"}
    initial_metrics: dict[str, Any] | None = None  # after DAPG's BC pre-training
    parts: dict[str, Any] = field(default_factory=dict)  # PARTS[algo]: optimisers, value, reward

    # ------------------------------------------------------------------ reading
    @property
    def last_success_rate(self) -> float | None:
        return self.history[-1].get("success_rate") if self.history else None

    def algo_config(self) -> _Config:
        """The run's algorithm config, rebuilt (what a resume continues with)."""
        return config_class(self.algo).from_dict(self.config)

    def policy_module(self, weights: Mapping[str, torch.Tensor] | None = None) -> GaussianMLPPolicy:
        """The policy (or, with `weights`, e.g. `best["policy"]`, another one of this run's
        policies) ready to evaluate or export."""
        weights = self.policy if weights is None else weights
        cfg = self.algo_config()
        policy = GaussianMLPPolicy(int(weights["in_shift"].shape[0]),
                                   int(weights["out_shift"].shape[0]), cfg.policy_hidden,
                                   min_log_std=cfg.min_log_std)
        policy.load_state_dict(dict(weights))
        return policy

    def check(self, algo: str, task_name: str) -> None:
        """Refuse to resume a state of another algorithm or task."""
        if self.algo != algo:
            raise ValueError(f"cannot resume a {self.algo!r} state with algorithm {algo!r}")
        if self.task != task_name:
            raise ValueError(f"cannot resume a state of task {self.task!r} on task {task_name!r}")

    # ------------------------------------------------------------------ stored layout
    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"format": STATE_FORMAT, "version": STATE_VERSION}
        for f in fields(self):
            if f.name != "parts":
                out[f.name] = getattr(self, f.name)
        out.update(self.parts)
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainingState:
        """Validate a stored state dict (any version this code wrote) and type it."""
        if not isinstance(data, Mapping) or data.get("format") != STATE_FORMAT:
            raise ValueError("not a DexStudio training state (no 'format': "
                             f"{STATE_FORMAT!r} in it)")
        version = data.get("version")
        if version != STATE_VERSION:
            raise ValueError(f"training state version {version!r} is not one this DexStudio "
                             f"reads (it reads version {STATE_VERSION})")
        algo = data.get("algo")
        if algo not in PARTS:
            raise ValueError(f"training state names an unknown algorithm {algo!r}; "
                             f"expected one of {', '.join(ALGORITHMS)}")
        common = [f.name for f in fields(cls) if f.name != "parts"]
        optional = {"history", "best", "initial_metrics"}
        missing = [k for k in (*common, *PARTS[algo]) if k not in data and k not in optional]
        if missing:
            raise ValueError(f"{algo} training state lacks {', '.join(missing)}")
        values = {k: data[k] for k in common if k in data}
        values["history"] = list(values.get("history") or [])
        return cls(**values, parts={k: data[k] for k in PARTS[algo]})

    @classmethod
    def coerce(cls, state: TrainingState | Mapping[str, Any]) -> TrainingState:
        return state if isinstance(state, TrainingState) else cls.from_dict(state)

    # ------------------------------------------------------------------ bytes and files
    def to_bytes(self) -> bytes:
        buffer = io.BytesIO()
        torch.save(self.to_dict(), buffer)
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> TrainingState:
        # weights_only: torch's restricted unpickler (tensors, containers, primitives only).
        return cls.from_dict(torch.load(io.BytesIO(data), weights_only=True))

    def save(self, path: str | Path, data: bytes | None = None) -> Path:
        """Write atomically (a reader never sees half a checkpoint); `data`: this state's
        `to_bytes()` when the caller has them already."""
        path = Path(path)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(self.to_bytes() if data is None else data)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | Path) -> TrainingState:
        return cls.from_bytes(Path(path).read_bytes())
