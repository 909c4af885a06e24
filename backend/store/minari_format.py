"""Demonstrations as Minari datasets: written by `dexstudio demos export --format minari` (a
folder) and `GET /api/demos/export?format=minari` (the same folder, zipped), read back by
`dexstudio demos import`.

Minari (the Farama Foundation's offline-RL dataset format, HDF5 storage) is where D4RL's Adroit
datasets live (`D4RL/door/human-v2`, ...). Our tasks' observations and actions are theirs
(gymnasium-robotics v1), so we use their layout, and read theirs:

- an episode of T steps: `observations` (T+1, obs_dim), the reset observation and then the one
  after each action; `actions` (T, act_dim) as recorded (human actions can exceed [-1, 1]);
  `rewards` (T,), the task's dense DAPG reward (not gymnasium-robotics v1's, see the README);
  `terminations` (T,) all False (no Adroit task ends itself); `truncations` (T,) True on the
  last step; `infos/success` (T+1,), whether the task's goal holds at that observation (False
  at the reset, as in D4RL's);
- its metadata `options/initial_state_dict/...`: what gymnasium-robotics'
  `env.reset(options=...)` takes to start the episode again;
- the dataset's env spec: the task's gymnasium-robotics v1 env (`Task.gymnasium_id`) with the
  task's horizon; spaces Box(-inf, inf, (obs_dim,)) and Box(-1, 1, (act_dim,)), float64 like
  the arrays stored.

DexStudio's own additions, which other readers can ignore: `infos/qpos`, `qvel`, `keypoints`,
`pso_active` (at the final observation NaN / False: not recorded) and an episode attribute
`dexstudio`, JSON: the demo's metadata and whether the final observation was recorded or
repeats the last one. So our export reads back as the same trajectories, bit for bit.

Datasets are read from and written to local folders only: nothing here downloads. All readers
validate every episode before returning (imports stay all-or-nothing). Must not import FastAPI.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import tempfile
import threading
import warnings
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import minari
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec
from minari.data_collector import EpisodeBuffer
from minari.dataset.minari_dataset import parse_dataset_id

from backend.core.trajectory import Trajectory, TrajectoryError
from backend.sim.tasks import default_config, task_class, task_names
from backend.store.formats import FormatError, ParsedDemo, check_dims

DEFAULT_DATASET_ID = "dexstudio/{task}/demos-v0"
#: Trajectory arrays with a row per observation, stored as infos (after `success`).
EXTRA_INFOS = ("qpos", "qvel", "keypoints", "pso_active")
EPISODE_ATTR = "dexstudio"
# Minari's documented local root: $MINARI_DATASETS_PATH, else ~/.minari/datasets.
ROOT_VARIABLE = "MINARI_DATASETS_PATH"
DEFAULT_ROOT = "~/.minari/datasets"

# create_dataset_from_buffers writes only under $MINARI_DATASETS_PATH, a variable of the whole
# process: exports (API threads) take turns at pointing it at their folder.
_ROOT_LOCK = threading.Lock()


def default_dataset_id(task: str) -> str:
    return DEFAULT_DATASET_ID.format(task=task)


def check_dataset_id(dataset_id: str) -> str:
    """`dataset_id` if Minari accepts it: `(namespace/)name-v<version>`. Its pattern admits
    only word characters, `-` and inner `/`, so the id is also a safe relative path."""
    try:
        parse_dataset_id(dataset_id)
    except (ValueError, TypeError) as exc:  # TypeError: no -v<version> (int(None))
        raise FormatError(f"bad Minari dataset id {dataset_id!r}: expected "
                          "(namespace/)name-v<version>, e.g. dexstudio/relocate/demos-v0") from exc
    return dataset_id


# ---------------------------------------------------------------------- writing
def write_dataset(demos: list[tuple[Trajectory, dict[str, Any]]], root: str | Path,
                  dataset_id: str) -> Path:
    """Write the demos (one task) as the Minari dataset `dataset_id` under the datasets root
    `root` (`root/<dataset_id>/data/...`, what `minari.load_dataset(dataset_id)` reads with
    MINARI_DATASETS_PATH=root). Refuses an id that exists; a failed write leaves nothing."""
    if not demos:
        raise FormatError("no demos to write")
    tasks = sorted({traj.task for traj, _ in demos})
    if len(tasks) > 1:
        raise FormatError(f"a Minari dataset holds one task; the selection spans {tasks}")
    check_dataset_id(dataset_id)
    root = Path(root).expanduser()
    target = root / dataset_id
    if target.exists():
        raise FormatError(f"a Minari dataset {dataset_id!r} already exists at {target}; choose "
                          "another dataset id (e.g. the next -v<version>) or delete it")
    root.mkdir(parents=True, exist_ok=True)
    # Built beside its destination (a hidden folder: Minari's listing skips it), then renamed.
    with tempfile.TemporaryDirectory(dir=root, prefix=".dexstudio-export-") as tmp:
        _create(demos, tasks[0], Path(tmp), dataset_id)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.rename(Path(tmp) / dataset_id, target)
    return target


def dataset_zip(demos: list[tuple[Trajectory, dict[str, Any]]], dataset_id: str) -> bytes:
    """The dataset as a zip of `<dataset_id>/data/...`: unzipped into a Minari datasets root
    it loads with `minari.load_dataset(dataset_id)`."""
    with tempfile.TemporaryDirectory(prefix="dexstudio-minari-") as tmp:
        folder = write_dataset(demos, tmp, dataset_id)
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
            for file in sorted(folder.rglob("*")):
                if file.is_file():
                    archive.write(file, file.relative_to(tmp).as_posix())
    return buffer.getvalue()


@contextlib.contextmanager
def _datasets_root(root: Path) -> Iterator[None]:
    with _ROOT_LOCK:
        previous = os.environ.get(ROOT_VARIABLE)
        os.environ[ROOT_VARIABLE] = str(root)
        try:
            yield
        finally:
            if previous is None:
                os.environ.pop(ROOT_VARIABLE, None)
            else:
                os.environ[ROOT_VARIABLE] = previous


def gymnasium_spec(task: str) -> EnvSpec:
    """The env spec of the task's gymnasium-robotics v1 twin, with the task's horizon. Written
    out rather than looked up: gymnasium-robotics' registry lives in its package `__init__`,
    which prints a notice to stderr on import (the test compares this with the registry)."""
    return EnvSpec(id=task_class(task).gymnasium_id,
                   entry_point=(f"gymnasium_robotics.envs.adroit_hand.adroit_{task}:"
                                f"AdroitHand{task.capitalize()}Env"),
                   max_episode_steps=default_config(task).horizon,
                   kwargs={"reward_type": "dense"})


def _create(demos: list[tuple[Trajectory, dict[str, Any]]], task: str, root: Path,
            dataset_id: str) -> None:
    spec = task_class(task)
    buffers, records = zip(*(_episode(traj, meta, i) for i, (traj, meta) in enumerate(demos)),
                           strict=True)
    demonstrators = {str(meta["demonstrator"]) for _, meta in demos if meta.get("demonstrator")}
    sources = sorted({str(meta["source"]) for _, meta in demos if meta.get("source")})
    with _datasets_root(root), warnings.catch_warnings():
        # Minari advises on every field left None (code_permalink, author_email, eval_env, and
        # env: see below): nothing to act on here.
        warnings.simplefilter("ignore", UserWarning)
        dataset = minari.create_dataset_from_buffers(
            dataset_id, list(buffers),
            observation_space=spaces.Box(-np.inf, np.inf, (spec.obs_dim,), np.float64),
            action_space=spaces.Box(-1.0, 1.0, (spec.act_dim,), np.float64),
            algorithm_name=f"DexStudio ({', '.join(sources) or 'demos'})",
            author=demonstrators or None, data_format="hdf5",
            description=(f"{len(demos)} {task} demonstrations exported from DexStudio. "
                         "Observations and actions as in gymnasium-robotics "
                         f"{spec.gymnasium_id}; rewards are the original DAPG (mj_envs) dense "
                         "reward; infos['success'] is the task's per-step goal; each episode's "
                         f"'{EPISODE_ATTR}' attribute holds its DexStudio record."))
    # The env spec goes in afterwards: given as `env`, Minari would build the env (importing
    # gymnasium-robotics) only to read the spaces we pass anyway.
    dataset.storage.update_metadata({"env_spec": gymnasium_spec(task).to_json()})
    dataset.storage.update_episode_metadata(list(records), range(len(records)))


def _episode(traj: Trajectory, meta: dict[str, Any], index: int
             ) -> tuple[EpisodeBuffer, dict[str, str]]:
    """One trajectory as Minari's episode buffer, and the episode attributes to add."""
    steps = traj.length
    recorded = traj.final_observation is not None
    last = traj.final_observation if recorded else traj.observations[-1]
    infos: dict[str, np.ndarray] = {}
    if traj.goal_achieved is not None:
        infos["success"] = np.concatenate([[False], traj.goal_achieved])
    for name in EXTRA_INFOS:
        value = getattr(traj, name)
        if value is not None:
            unknown = np.nan if value.dtype.kind == "f" else False
            infos[name] = np.concatenate([value, np.full((1, *value.shape[1:]), unknown,
                                                         value.dtype)])
    truncations = np.zeros(steps, dtype=bool)
    truncations[-1] = True
    buffer = EpisodeBuffer(
        id=index, observations=np.concatenate([traj.observations, last[None]]),
        actions=traj.actions, rewards=traj.rewards, terminations=np.zeros(steps, dtype=bool),
        truncations=truncations, infos=infos,
        options={"initial_state_dict": dict(traj.init_state)} if traj.init_state else None)
    record = {"task": traj.task, "meta": meta, "final_observation": recorded}
    return buffer, {EPISODE_ATTR: json.dumps(record)}


# ---------------------------------------------------------------------- reading
def resolve(path_or_id: str | Path) -> Path:
    """The `data` folder of a local Minari dataset: given a dataset folder (holding `data/`),
    its `data/` folder, or a dataset id in the local datasets root. Never downloads."""
    path = Path(path_or_id).expanduser()
    for candidate in (path / "data", path):
        if (candidate / "metadata.json").is_file():
            return candidate
    root = Path(os.environ.get(ROOT_VARIABLE) or DEFAULT_ROOT).expanduser()
    by_id = root / str(path_or_id) / "data"
    if not path.is_absolute() and (by_id / "metadata.json").is_file():
        return by_id
    raise FormatError(
        f"no Minari dataset at {str(path_or_id)!r}: neither a folder holding data/metadata.json nor a "
        f"dataset id under {root} (${ROOT_VARIABLE}); datasets are never downloaded here "
        "(`minari download ID` fetches one into that root)")


def gymnasium_task(env_id: str | None) -> str | None:
    """Our task whose gymnasium-robotics twin is `env_id`, or None."""
    return next((name for name in task_names() if task_class(name).gymnasium_id == env_id), None)


def read_dataset(path_or_id: str | Path, task: str | None = None
                 ) -> tuple[str, str, list[ParsedDemo]]:
    """(task, dataset id, demos) of a local Minari dataset: one of ours, or one in the D4RL
    Adroit layout. The task is the dataset's env's unless given; a given task must agree with
    the env, and the arrays with the task's dimensions."""
    data_path = resolve(path_or_id)
    try:
        dataset = minari.MinariDataset(data_path)
    except Exception as exc:  # a broken dataset fails in h5py, json or gymnasium alike
        raise FormatError(f"{data_path}: not a readable Minari dataset "
                          f"({type(exc).__name__}: {exc})") from exc
    env_id = dataset.env_spec.id if dataset.env_spec is not None else None
    found = gymnasium_task(env_id)
    if env_id is not None and found is None:
        raise FormatError(f"Minari dataset {dataset.id}: env {env_id!r} is none of our tasks' "
                          f"({', '.join(task_class(n).gymnasium_id for n in task_names())})")
    if task is None:
        if found is None:
            raise FormatError(f"Minari dataset {dataset.id} names no env: give its task")
        task = found
    elif found is not None and found != task:
        raise FormatError(f"Minari dataset {dataset.id}: recorded in {env_id} (task {found!r}), "
                          f"imported as {task!r}")
    spec = task_class(task)
    attributes = dataset.storage.get_episode_metadata(dataset.episode_indices)
    demos = [_parse_episode(episode, attrs, task, dataset.id, spec.obs_dim, spec.act_dim)
             for episode, attrs in zip(dataset.iterate_episodes(), attributes, strict=True)]
    if not demos:
        raise FormatError(f"Minari dataset {dataset.id} holds no episodes")
    return task, dataset.id, demos


def _parse_episode(episode: minari.EpisodeData, attrs: dict[str, Any], task: str,
                   dataset_id: str, obs_dim: int, act_dim: int) -> ParsedDemo:
    where = f"Minari dataset {dataset_id} episode {episode.id}"
    observations = episode.observations
    if not isinstance(observations, np.ndarray) or observations.ndim != 2:
        raise FormatError(f"{where}: observations must be a (T+1, obs_dim) array (our tasks "
                          f"observe flat vectors), got {type(observations).__name__}")
    steps = len(episode.rewards)
    if observations.shape[0] not in (steps, steps + 1):
        raise FormatError(f"{where}: {observations.shape[0]} observations for {steps} steps "
                          f"(expected {steps + 1})")
    record = json.loads(attrs[EPISODE_ATTR]) if EPISODE_ATTR in attrs else {}
    final = observations[steps] if observations.shape[0] == steps + 1 else None
    if not record.get("final_observation", True):
        final = None  # our export repeated the last observation: it was not recorded
    infos = episode.infos or {}
    arrays: dict[str, Any] = {"goal_achieved": _success(infos.get("success"), steps, where)}
    for name in EXTRA_INFOS:
        value = infos.get(name)
        # One row per observation, as we write them; a foreign dataset's other infos of these
        # names (other lengths) are not ours to interpret.
        if isinstance(value, np.ndarray) and value.ndim >= 1 and len(value) == steps + 1:
            arrays[name] = value[:steps]
    init = (attrs.get("options") or {}).get("initial_state_dict") or {}
    try:
        trajectory = Trajectory(
            task=task, observations=observations[:steps], actions=episode.actions,
            rewards=episode.rewards, final_observation=final,
            init_state={str(k): np.asarray(v) for k, v in init.items()}, **arrays)
    except (TrajectoryError, TypeError, ValueError) as exc:
        raise FormatError(f"{where}: {exc}") from exc
    check_dims(trajectory, where, obs_dim, act_dim)
    meta = record.get("meta")
    if not isinstance(meta, dict):  # not one of ours: say where it came from
        meta = {"demonstrator": f"minari:{dataset_id}",
                "extra": {"minari": {"dataset_id": dataset_id, "episode": int(episode.id)}}}
    return ParsedDemo(trajectory, {k: v for k, v in meta.items() if k != "id"})


def _success(value: Any, steps: int, where: str) -> np.ndarray | None:
    """Per-step goal (after each action) from infos['success'] of T+1 (D4RL's, from the reset
    on) or T entries."""
    if value is None:
        return None
    success = np.asarray(value).reshape(-1)
    if len(success) == steps + 1:
        return success[1:].astype(bool)
    if len(success) == steps:
        return success.astype(bool)
    raise FormatError(f"{where}: infos['success'] has {len(success)} entries for {steps} steps")
