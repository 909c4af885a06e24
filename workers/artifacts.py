"""What a run leaves behind besides metrics: policy files, reward-map arrays, a video.

Policies are stored as the bytes of a `torch.save`d plain dict (DexStudio's policy format,
readable with `torch.load(weights_only=True)`); TorchScript is produced from it on download.
Reward maps (AIRL on relocate) are JSON with the xy heatmap and the reward-vs-distance curve
(thesis fig. 6.1), computed from the discriminator stored in a checkpoint. The video (WebM)
shows the final policy's first evaluation episodes (mean action, the run's eval_seed).
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from backend.core.trajectory import Trajectory
from backend.learn.export import policy_bytes
from backend.learn.reward_maps import OBJ_TGT, REWARD_MAP_TASKS


def _policy_meta(state: dict[str, Any], policy: Any, iteration: int,
                 success_rate: float | None) -> dict[str, Any]:
    return {"iteration": iteration, "success_rate": success_rate, "algo": state.get("algo"),
            "task": state.get("task"), "obs_dim": policy.obs_dim, "act_dim": policy.act_dim}


def _last_success(state: dict[str, Any]) -> float | None:
    history = state.get("history") or []
    return history[-1].get("success_rate") if history else None


def policy_artifact(state: dict[str, Any], task: Any) -> tuple[bytes, dict[str, Any]]:
    """(file bytes, metadata) of the policy in a training state."""
    from backend.learn.training import policy_from_state

    policy = policy_from_state(state)
    meta = _policy_meta(state, policy, int(state["iteration"]), _last_success(state))
    return policy_bytes(policy, task.name, meta), meta


def best_policy_artifact(result: Any, task: Any) -> tuple[int, bytes, dict[str, Any]] | None:
    """(iteration, bytes, metadata) of the best-evaluated policy of a finished run."""
    from backend.learn.training import policy_from_state

    if not result.best:
        return None
    state = {**result.state, "policy": result.best["policy"]}
    policy = policy_from_state(state)
    iteration = int(result.best["iteration"])
    meta = _policy_meta(state, policy, iteration, result.best["success_rate"])
    return iteration, policy_bytes(policy, task.name, meta), meta


def reference_for_maps(task: Any, demos: Sequence[Trajectory]) -> tuple[np.ndarray, np.ndarray] | None:
    """(reference observation, target position) for relocate reward maps: the first demo's
    step with the object nearest the target (hand holding the ball at the goal)."""
    if task.name not in REWARD_MAP_TASKS or not demos:
        return None
    demo = demos[0]
    distances = np.linalg.norm(demo.observations[:, OBJ_TGT:OBJ_TGT + 3], axis=1)
    reference = demo.observations[int(np.argmin(distances))].copy()
    target = np.asarray(demo.init_state.get("target_pos", np.zeros(3)), dtype=np.float64)
    return reference, target


def reward_map_artifact(state: dict[str, Any], task: Any,
                        reference: tuple[np.ndarray, np.ndarray] | None
                        ) -> tuple[bytes, dict[str, Any]] | None:
    """JSON bytes of the learned reward's maps, or None (not AIRL, or not relocate)."""
    from backend.learn.airl import state_reward_fn
    from backend.learn.reward_maps import reward_map_xy, reward_vs_distance
    from backend.learn.training import discriminator_from_state

    if reference is None:
        return None
    disc = discriminator_from_state(state, task)
    if disc is None:
        return None
    reference_obs, target = reference
    fn = state_reward_fn(disc)
    xy = reward_map_xy(fn, reference_obs, task=task, target_position=target)
    curve = reward_vs_distance(fn, reference_obs, task=task)
    body = {
        "task": task.name, "algo": state.get("algo"), "source": "g(s), the learned state reward",
        "heatmap": {"x": xy["x"].tolist(), "y": xy["y"].tolist(), "values": xy["values"].tolist(),
                    "target": target.tolist(), "extent": xy["extent"],
                    "units": "offset of the object from the target, metres"},
        "distance_curve": {k: np.asarray(v).tolist() for k, v in curve.items()},
    }
    return json.dumps(body).encode(), {"iteration": int(state["iteration"])}


def evaluation_video_artifact(state: dict[str, Any], task: Any, *, episodes: int, camera: str,
                              size: str, fps: float, sampler_threads: int = 1
                              ) -> tuple[bytes, dict[str, Any]]:
    """(WebM bytes, metadata) of `episodes` evaluation episodes of the state's policy, from
    the initial states of the run's own evaluations (its eval_seed)."""
    from backend.learn.evaluation import evaluation_video
    from backend.learn.training import config_from_state, policy_from_state
    from backend.sim.render import RenderOptions
    from backend.sim.sampler import ThreadedSampler

    options = RenderOptions.from_text(camera=camera, size=size, fps=fps)
    _, cfg = config_from_state(state)
    with tempfile.TemporaryDirectory(prefix="dexstudio-video-") as folder, \
            ThreadedSampler(task, n_envs=episodes, n_threads=min(sampler_threads, episodes)) as sampler:
        path = Path(folder) / "evaluation.webm"
        info = evaluation_video(policy_from_state(state), task, sampler, path, episodes,
                                seed=cfg.eval_seed, options=options)
        data = path.read_bytes()
    info.pop("path")
    return data, {**info, "iteration": int(state["iteration"]), "bytes": len(data)}
