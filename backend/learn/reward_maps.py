"""Pictures of a learned reward (thesis fig. 6.1) as arrays ready to plot.

`reward_map_xy`: the reward over object positions on an xy grid around the target, at the
target's height, with the rest of the state from a reference observation; `reward_vs_distance`:
the reward against the object–target distance, averaged over horizontal directions. For
relocate the observation's three relative vectors are recomputed consistently from the moved
object: obj−tgt is the grid offset; palm−obj and palm−tgt follow either from a palm that holds
the ball (moves with it: the reference's palm−obj is kept) or from a palm that stays where the
reference has it. `reward_along_demos`: the reward over each demo's time steps, successful and
failed demos apart (any task). Must not import FastAPI or the store.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from backend.core.trajectory import Trajectory
from backend.sim.env import Simulation
from backend.sim.tasks import Relocate, Task

# Relocate observation layout: hand qpos (30) · palm−obj · palm−tgt · obj−tgt (its obs_fields).
PALM_OBJ, PALM_TGT, OBJ_TGT = (Relocate.obs_fields[f].start for f in (
    "palm_to_object", "palm_to_target", "object_to_target"))

RewardFn = Callable[[np.ndarray], np.ndarray]

#: Algorithms whose learned reward has a state-only part to draw: AIRL's g(s), GCL's −c(s).
#: GAIL's discriminator D(s, a) needs an action at every point, so it gets no maps.
REWARD_MAP_ALGOS = frozenset({"airl", "gcl"})
#: Tasks whose observation locates an object against a target (the maps' axes).
REWARD_MAP_TASKS = frozenset({"relocate"})


def reward_maps_available(algo: str, task: str) -> bool:
    """Whether a run of `algo` on `task` writes reward maps (at each checkpoint): what the
    run page and the REST record say, so neither repeats the rule."""
    return algo in REWARD_MAP_ALGOS and task in REWARD_MAP_TASKS


def _reward_fn(reward: Any) -> RewardFn:
    """An AIRLReward (its g) or any callable observations (N, obs_dim) → (N,)."""
    if hasattr(reward, "state_reward"):
        return reward.state_reward
    if callable(reward):
        return reward
    raise TypeError(f"reward must be an AIRLReward or a callable, got {type(reward).__name__}")


def _check_task(task: Task | str) -> None:
    name = task if isinstance(task, str) else task.name
    if name not in REWARD_MAP_TASKS:
        raise ValueError(f"reward maps are defined for relocate (object and target positions in "
                         f"the observation), not {name!r}")


def reference_observation(task: Task, state: dict[str, Any]) -> np.ndarray:
    """The observation (obs_dim,) of an init_state_dict (e.g. a demo's initial state)."""
    return Simulation(task).reset(state)


def observations_for_offsets(reference: np.ndarray, offsets: np.ndarray, *,
                             hold_object: bool = True) -> np.ndarray:
    """Relocate observations with the object at target + offsets (N, 3) (N, 39).

    The hand joints come from `reference` (39,); obj−tgt = offset; with `hold_object` the
    palm moves with the object (palm−obj from the reference), else the palm stays
    (palm−tgt from the reference)."""
    ref = np.asarray(reference, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.float64).reshape(-1, 3)
    obs = np.repeat(ref[None], len(offsets), axis=0)
    obs[:, OBJ_TGT:OBJ_TGT + 3] = offsets
    if hold_object:
        palm_obj = ref[PALM_OBJ:PALM_OBJ + 3]
        obs[:, PALM_OBJ:PALM_OBJ + 3] = palm_obj
        obs[:, PALM_TGT:PALM_TGT + 3] = palm_obj + offsets
    else:
        palm_tgt = ref[PALM_TGT:PALM_TGT + 3]
        obs[:, PALM_TGT:PALM_TGT + 3] = palm_tgt
        obs[:, PALM_OBJ:PALM_OBJ + 3] = palm_tgt - offsets
    return obs


def reward_map_xy(reward: Any, reference: np.ndarray, *, task: Task | str = "relocate",
                  extent: float = 0.3, resolution: int = 41, hold_object: bool = True,
                  target_position: np.ndarray | None = None) -> dict[str, Any]:
    """Learned reward over an xy grid of object positions around the target (target height).

    Returns {"x": (nx,), "y": (ny,) offsets from the target in metres, "values": (ny, nx)
    reward (row j = y[j]), "target": (3,) target position if given (x/y + target = world
    coordinates), "extent", "hold_object"}: `plt.imshow(values, extent=…)`-ready.
    """
    _check_task(task)
    if resolution < 2 or extent <= 0:
        raise ValueError(f"need resolution >= 2 and extent > 0, got {resolution}, {extent}")
    fn = _reward_fn(reward)
    xs = np.linspace(-extent, extent, resolution)
    ys = np.linspace(-extent, extent, resolution)
    gx, gy = np.meshgrid(xs, ys)
    offsets = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    values = np.asarray(fn(observations_for_offsets(reference, offsets, hold_object=hold_object)))
    return {"x": xs, "y": ys, "values": values.reshape(gy.shape),
            "target": None if target_position is None else np.asarray(target_position, float),
            "extent": extent, "hold_object": hold_object}


def reward_vs_distance(reward: Any, reference: np.ndarray, *, task: Task | str = "relocate",
                       max_distance: float = 0.4, points: int = 41, directions: int = 16,
                       hold_object: bool = True) -> dict[str, np.ndarray]:
    """Learned reward against the object–target distance (thesis fig. 6.1), over
    `directions` horizontal directions per distance.

    Returns {"distance": (P,), "mean", "std", "min", "max": (P,)}.
    """
    _check_task(task)
    fn = _reward_fn(reward)
    distances = np.linspace(0.0, max_distance, points)
    angles = np.linspace(0.0, 2 * np.pi, directions, endpoint=False)
    unit = np.stack([np.cos(angles), np.sin(angles), np.zeros(directions)], axis=1)
    offsets = (distances[:, None, None] * unit[None]).reshape(-1, 3)
    values = np.asarray(fn(observations_for_offsets(reference, offsets, hold_object=hold_object)))
    values = values.reshape(points, directions)
    return {"distance": distances, "mean": values.mean(1), "std": values.std(1),
            "min": values.min(1), "max": values.max(1)}


def reward_along_demos(reward: Any, task: Task, demos: Sequence[Trajectory], *,
                       max_points: int = 200) -> dict[str, Any]:
    """The learned state reward along each demonstration (why an AIRL run fails: does g rise
    towards the goal, and does it pay the failed demos as well as the successful ones?).

    Any task (g sees observations only). Returns {"demos": [{"index", "success" (the task's
    episode rule; None without goal flags), "steps": (≤ max_points,), "reward": (same,)}],
    "groups": {"successful" | "failed": {"count", "progress": (21,) fraction of the episode,
    "mean": (21,) mean reward there}}}: long demos are subsampled to `max_points` steps.
    """
    if max_points < 2:
        raise ValueError(f"max_points must be >= 2, got {max_points}")
    fn = _reward_fn(reward)
    progress = np.linspace(0.0, 1.0, 21)
    items, by_group = [], {"successful": [], "failed": []}
    for index, demo in enumerate(demos):
        values = np.asarray(fn(demo.observations), dtype=np.float64)
        steps = np.unique(np.linspace(0, demo.length - 1, min(max_points, demo.length))
                          .round().astype(int))
        success = (None if demo.goal_achieved is None
                   else bool(task.episode_success(demo.goal_achieved)))
        items.append({"index": index, "success": success, "steps": steps,
                      "reward": values[steps]})
        if success is not None and demo.length > 1:
            at = np.interp(progress * (demo.length - 1), np.arange(demo.length), values)
            by_group["successful" if success else "failed"].append(at)
    groups = {name: {"count": len(curves), "progress": progress,
                     "mean": np.mean(curves, axis=0) if curves else None}
              for name, curves in by_group.items()}
    return {"demos": items, "groups": groups}
