"""What a run leaves behind besides metrics: policy files, reward-map arrays, a video.

Policies are stored as the bytes of a `torch.save`d plain dict (DexStudio's policy format,
readable with `torch.load(weights_only=True)`); TorchScript is produced from it on download.
Reward maps (AIRL on relocate) are JSON with the xy heatmap and the reward-vs-distance curve
(thesis fig. 6.1), computed from the discriminator stored in a checkpoint; so is the reward
along the training demos (AIRL, any task), successful and failed ones apart. The video (WebM)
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
from backend.learn.state import TrainingState

#: What the drawn state reward is, per algorithm.
SOURCES = {"airl": "g(s), the learned state reward", "gcl": "−c(s), the learned state cost"}


def _policy_meta(state: TrainingState, policy: Any, iteration: int,
                 success_rate: float | None) -> dict[str, Any]:
    return {"iteration": iteration, "success_rate": success_rate, "algo": state.algo,
            "task": state.task, "obs_dim": policy.obs_dim, "act_dim": policy.act_dim}


def policy_artifact(state: TrainingState, task: Any) -> tuple[bytes, dict[str, Any]]:
    """(file bytes, metadata) of the policy in a training state."""
    policy = state.policy_module()
    meta = _policy_meta(state, policy, state.iteration, state.last_success_rate)
    return policy_bytes(policy, task.name, meta), meta


def best_policy_artifact(state: TrainingState, task: Any
                         ) -> tuple[int, bytes, dict[str, Any]] | None:
    """(iteration, bytes, metadata) of the best-evaluated policy of a finished run."""
    if not state.best:
        return None
    policy = state.policy_module(state.best["policy"])
    iteration = int(state.best["iteration"])
    meta = _policy_meta(state, policy, iteration, state.best["success_rate"])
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


def reward_map_artifact(state: TrainingState, task: Any,
                        reference: tuple[np.ndarray, np.ndarray] | None,
                        fn: Any = None) -> tuple[bytes, dict[str, Any]] | None:
    """JSON bytes of the learned reward's maps, or None (not AIRL, or not relocate)."""
    from backend.learn.reward_maps import reward_map_xy, reward_vs_distance
    from backend.learn.training import state_reward_from_state

    if reference is None:
        return None
    fn = fn if fn is not None else state_reward_from_state(state, task)
    if fn is None:
        return None
    reference_obs, target = reference
    xy = reward_map_xy(fn, reference_obs, task=task, target_position=target)
    curve = reward_vs_distance(fn, reference_obs, task=task)
    body = {
        "task": task.name, "algo": state.algo, "source": SOURCES[state.algo],
        "heatmap": {"x": xy["x"].tolist(), "y": xy["y"].tolist(), "values": xy["values"].tolist(),
                    "target": target.tolist(), "extent": xy["extent"],
                    "units": "offset of the object from the target, metres"},
        "distance_curve": {k: np.asarray(v).tolist() for k, v in curve.items()},
    }
    return json.dumps(body).encode(), {"iteration": state.iteration}


def demo_reward_artifact(state: TrainingState, task: Any, demos: Sequence[Trajectory],
                         demo_ids: Sequence[int], fn: Any = None
                         ) -> tuple[bytes, dict[str, Any]] | None:
    """JSON bytes of the learned state reward along each training demo, or None (not
    AIRL or GCL)."""
    from backend.learn.reward_maps import reward_along_demos
    from backend.learn.training import state_reward_from_state

    if not demos:
        return None
    fn = fn if fn is not None else state_reward_from_state(state, task)
    if fn is None:
        return None
    body = reward_along_demos(fn, task, demos)
    ids = list(demo_ids) if len(demo_ids) == len(demos) else [None] * len(demos)
    for item, demo_id in zip(body["demos"], ids, strict=True):
        item["demo_id"] = demo_id
    body.update(task=task.name, algo=state.algo, source=SOURCES[state.algo])
    return json.dumps(_plain(body)).encode(), {"iteration": state.iteration}


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


def evaluation_video_artifact(state: TrainingState, task: Any, *, episodes: int, camera: str,
                              size: str, fps: float, sampler_threads: int = 1
                              ) -> tuple[bytes, dict[str, Any]]:
    """(WebM bytes, metadata) of `episodes` evaluation episodes of the state's policy, from
    the initial states of the run's own evaluations (its eval_seed)."""
    from backend.learn.evaluation import evaluation_video
    from backend.sim.render import RenderOptions
    from backend.sim.sampler import ThreadedSampler

    options = RenderOptions.from_text(camera=camera, size=size, fps=fps)
    cfg = state.algo_config()
    with tempfile.TemporaryDirectory(prefix="dexstudio-video-") as folder, \
            ThreadedSampler(task, n_envs=episodes, n_threads=min(sampler_threads, episodes)) as sampler:
        path = Path(folder) / "evaluation.webm"
        info = evaluation_video(state.policy_module(), task, sampler, path, episodes,
                                seed=cfg.eval_seed, options=options)
        data = path.read_bytes()
    info.pop("path")
    return data, {**info, "iteration": state.iteration, "bytes": len(data)}
