"""Demonstrations as a LeRobotDataset folder (codebase version v3.0, the format `lerobot` 0.4
reads): written by `dexstudio demos export --format lerobot`, `dexstudio datasets export
--format lerobot` and `GET /api/demos/export?format=lerobot` (the folder, zipped).

The layout (LeRobot's `lerobot/datasets/utils.py` constants and `create_empty_dataset_info`):

    meta/info.json                             version, fps, totals, path templates, features
    meta/stats.json                            per-feature min/max/mean/std/count (+ quantiles)
    meta/tasks.parquet                         the task strings (pandas index `task`), task_index
    meta/episodes/chunk-000/file-000.parquet   one row an episode: length, where its frames
                                               and video are, its own stats
    data/chunk-000/file-000.parquet            one row a frame, many episodes a file
    videos/observation.images.<camera>/chunk-000/file-000.mp4
                                               the episodes' frames one after another

A frame is one control step (fps = the control rate, 100 Hz): `observation.state` is the
observation the policy saw, `action` what was commanded, `next.reward` the task's dense DAPG
reward, `next.success` the task's goal after the action and `next.done` True on the last
step. Vectors are float32 (LeRobot's convention), stored as fixed-size lists. Video frames are
drawn by the product's renderer (`backend.sim.render`) from the recorded joint states, one
per step, as MPEG-4 part 2 in MP4 (the codec OpenCV's wheel encodes; FFmpeg, PyAV and
torchcodec decode it). DexStudio's lineage rides in extra episode columns (`dexstudio/demo_id`,
`dexstudio/source`, `dexstudio/demonstrator`) that LeRobot's loader carries along unread.

The `lerobot` package itself does not install beside this project's torch pin (lerobot 0.4.4
requires torch < 2.11); tests/test_lerobot_export.py reads an export with pyarrow and checks it
against the format's documented schema instead. Must not import FastAPI.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from backend.core.trajectory import Trajectory
from backend.sim import constants as C
from backend.sim.env import Simulation
from backend.sim.render import STUDIO_CAMERA, FrameRenderer, RenderOptions, drawable
from backend.sim.tasks import load as load_task
from backend.sim.video import VideoWriter
from backend.store.formats import FormatError

CODEBASE_VERSION = "v3.0"
ROBOT_TYPE = "adroit_hand"
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 500
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
#: The natural-language task of each Adroit task (LeRobot datasets name a task per episode).
INSTRUCTIONS = {
    "relocate": "Pick up the ball and carry it to the green target.",
    "door": "Undo the latch and swing the door open.",
    "hammer": "Pick up the hammer and drive the nail into the board.",
    "pen": "Turn the pen in the hand to the target orientation.",
}
#: At most this many frames of an episode feed its image statistics (LeRobot samples too).
_IMAGE_STAT_FRAMES = 50


@dataclass(frozen=True)
class LeRobotExport:
    """What `write_dataset` wrote."""

    path: Path
    episodes: int
    frames: int
    videos: int

    def to_dict(self) -> dict[str, Any]:
        return {"path": str(self.path), "episodes": self.episodes, "frames": self.frames,
                "videos": self.videos, "codebase_version": CODEBASE_VERSION}


def write_dataset(demos: list[tuple[Trajectory, dict[str, Any]]], folder: str | Path, *,
                  video: RenderOptions | None = RenderOptions()) -> LeRobotExport:
    """Write the demos (one task) as a LeRobotDataset folder `folder` (it must not exist).

    `video`: the camera and frame size of `observation.images.<camera>` (its fps is always
    the dataset's, one frame a control step); None writes no video. A failure leaves nothing."""
    if not demos:
        raise FormatError("no demos to write")
    tasks = sorted({traj.task for traj, _ in demos})
    if len(tasks) > 1:
        raise FormatError(f"a LeRobot export holds one task; the selection spans {tasks}")
    folder = Path(folder).expanduser()
    if folder.exists():
        raise FormatError(f"{folder} exists; a LeRobot export goes into a new folder "
                          "(nothing was written)")
    folder.parent.mkdir(parents=True, exist_ok=True)
    # Built beside its destination, then renamed: a failure leaves no half-written folder.
    with tempfile.TemporaryDirectory(dir=folder.parent, prefix=".dexstudio-lerobot-") as tmp:
        result = _Writer(tasks[0], Path(tmp) / "dataset", video).write(demos)
        os.rename(Path(tmp) / "dataset", folder)
    return LeRobotExport(path=folder, episodes=result.episodes, frames=result.frames,
                         videos=result.videos)


def dataset_zip(demos: list[tuple[Trajectory, dict[str, Any]]], name: str, *,
                video: RenderOptions | None = RenderOptions()) -> bytes:
    """The export as a zip of `<name>/meta/...`, `<name>/data/...`, `<name>/videos/...`."""
    with tempfile.TemporaryDirectory(prefix="dexstudio-lerobot-") as tmp:
        folder = write_dataset(demos, Path(tmp) / name, video=video).path
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
            for file in sorted(folder.rglob("*")):
                if file.is_file():
                    archive.write(file, file.relative_to(tmp).as_posix())
    return buffer.getvalue()


def control_rate(task_name: str) -> float:
    """Frames per second of a task's export: its control rate (100 Hz for the Adroit tasks)."""
    return 1.0 / (C.TIMESTEP * load_task(task_name).config.frame_skip)


class _Writer:
    def __init__(self, task_name: str, root: Path, video: RenderOptions | None) -> None:
        self.task = load_task(task_name)
        self.root = root
        (root / "meta").mkdir(parents=True)
        self.video = video
        self.video_key = f"observation.images.{video.camera}" if video else None
        self.fps = 1.0 / (C.TIMESTEP * self.task.config.frame_skip)

    def write(self, demos: list[tuple[Trajectory, dict[str, Any]]]) -> LeRobotExport:
        trajectories = [traj for traj, _ in demos]
        dims = {(t.observations.shape[1], t.actions.shape[1]) for t in trajectories}
        if len(dims) > 1:
            raise FormatError(f"the demos' (observation, action) sizes differ: {sorted(dims)}; "
                              "export one control mode at a time")
        obs_dim, act_dim = dims.pop()
        with_success = all(t.goal_achieved is not None for t in trajectories)
        features = self._features(obs_dim, act_dim, with_success)
        instruction = INSTRUCTIONS[self.task.name]
        episodes: list[dict[str, Any]] = []
        per_episode_stats: list[dict[str, dict[str, np.ndarray]]] = []
        file_index, frames_in_file, bytes_in_file = 0, 0, 0
        columns: dict[str, list[np.ndarray]] = {}
        renderer_state = _VideoFiles(self) if self.video else None
        index = 0
        try:
            for e, (traj, meta) in enumerate(demos):
                frame_bytes = 4 * (obs_dim + act_dim) + 40
                if frames_in_file and (bytes_in_file + traj.length * frame_bytes
                                       > DATA_FILES_SIZE_IN_MB * 1024 * 1024):
                    self._write_data(columns, file_index)
                    columns, file_index, frames_in_file, bytes_in_file = {}, file_index + 1, 0, 0
                    if renderer_state:
                        renderer_state.next_file(file_index)
                frame = self._frame_columns(traj, e, index, with_success)
                for name, values in frame.items():
                    columns.setdefault(name, []).append(values)
                stats = {name: _stats(values) for name, values in frame.items()
                         if name in features and features[name]["dtype"] != "video"}
                row: dict[str, Any] = {
                    "episode_index": e, "tasks": [instruction], "length": traj.length,
                    "data/chunk_index": file_index // CHUNKS_SIZE,
                    "data/file_index": file_index % CHUNKS_SIZE,
                    "dataset_from_index": index, "dataset_to_index": index + traj.length,
                }
                if renderer_state:
                    start, image_stats = renderer_state.append(traj)
                    stats[self.video_key] = image_stats
                    row.update({
                        f"videos/{self.video_key}/chunk_index": file_index // CHUNKS_SIZE,
                        f"videos/{self.video_key}/file_index": file_index % CHUNKS_SIZE,
                        f"videos/{self.video_key}/from_timestamp": start / self.fps,
                        f"videos/{self.video_key}/to_timestamp": (start + traj.length) / self.fps,
                    })
                row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                            "dexstudio/demo_id": int(meta.get("id", -1)),
                            "dexstudio/source": str(meta.get("source", "")),
                            "dexstudio/demonstrator": str(meta.get("demonstrator", ""))})
                for name, values in stats.items():
                    for stat, value in values.items():
                        row[f"stats/{name}/{stat}"] = np.asarray(value).tolist()
                episodes.append(row)
                per_episode_stats.append(stats)
                index += traj.length
                frames_in_file += traj.length
                bytes_in_file += traj.length * frame_bytes
            self._write_data(columns, file_index)
        finally:
            if renderer_state:
                renderer_state.close()
        self._write_episodes(episodes)
        self._write_tasks([instruction])
        stats = _aggregate(per_episode_stats)
        (self.root / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": ROBOT_TYPE,
            "total_episodes": len(demos), "total_frames": index, "total_tasks": 1,
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB, "fps": self.fps,
            "splits": {"train": f"0:{len(demos)}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.video else None, "features": features,
        }
        (self.root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
        return LeRobotExport(path=self.root, episodes=len(demos), frames=index,
                             videos=renderer_state.files if renderer_state else 0)

    def _features(self, obs_dim: int, act_dim: int, with_success: bool) -> dict[str, Any]:
        features: dict[str, Any] = {
            "observation.state": {"dtype": "float32", "shape": [obs_dim],
                                  "names": self._observation_names(obs_dim)},
            "action": {"dtype": "float32", "shape": [act_dim],
                       "names": self._actuator_names(act_dim)},
            "next.reward": {"dtype": "float32", "shape": [1], "names": None},
            "next.done": {"dtype": "bool", "shape": [1], "names": None},
        }
        if with_success:
            features["next.success"] = {"dtype": "bool", "shape": [1], "names": None}
        if self.video:
            features[self.video_key] = {
                "dtype": "video", "shape": [self.video.height, self.video.width, 3],
                "names": ["height", "width", "channels"],
                "info": {"video.height": self.video.height, "video.width": self.video.width,
                         "video.codec": "mpeg4", "video.pix_fmt": "yuv420p",
                         "video.is_depth_map": False, "video.fps": self.fps,
                         "video.channels": 3, "has_audio": False}}
        for name in ("timestamp",):
            features[name] = {"dtype": "float32", "shape": [1], "names": None}
        for name in ("frame_index", "episode_index", "index", "task_index"):
            features[name] = {"dtype": "int64", "shape": [1], "names": None}
        return features

    def _observation_names(self, obs_dim: int) -> list[str] | None:
        names: list[str] = []
        for field, part in sorted(self.task.obs_fields.items(), key=lambda kv: kv[1].start):
            size = len(range(*part.indices(obs_dim)))
            names += [field] if size == 1 else [f"{field}.{i}" for i in range(size)]
        return names if len(names) == obs_dim else None  # velocity control: another layout

    def _actuator_names(self, act_dim: int) -> list[str] | None:
        model = self.task.model
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, i) or f"actuator_{i}"
                 for i in range(model.nu)]
        return names if len(names) == act_dim else None

    def _frame_columns(self, traj: Trajectory, episode: int, start: int,
                       with_success: bool) -> dict[str, np.ndarray]:
        steps = traj.length
        done = np.zeros(steps, dtype=bool)
        done[-1] = True
        columns = {
            "observation.state": traj.observations.astype(np.float32),
            "action": traj.actions.astype(np.float32),
            "next.reward": traj.rewards.astype(np.float32),
            "next.done": done,
            "timestamp": (np.arange(steps) / self.fps).astype(np.float32),
            "frame_index": np.arange(steps, dtype=np.int64),
            "episode_index": np.full(steps, episode, dtype=np.int64),
            "index": np.arange(start, start + steps, dtype=np.int64),
            "task_index": np.zeros(steps, dtype=np.int64),
        }
        if with_success:
            columns["next.success"] = np.asarray(traj.goal_achieved, dtype=bool)
        return columns

    def _write_data(self, columns: dict[str, list[np.ndarray]], file_index: int) -> None:
        arrays, names = [], []
        for name, parts in columns.items():
            values = np.concatenate(parts)
            if values.ndim == 2:
                arrays.append(pa.FixedSizeListArray.from_arrays(
                    pa.array(values.reshape(-1)), values.shape[1]))
            else:
                arrays.append(pa.array(values))
            names.append(name)
        path = self.root / DATA_PATH.format(chunk_index=file_index // CHUNKS_SIZE,
                                            file_index=file_index % CHUNKS_SIZE)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_arrays(arrays, names=names), path)

    def _write_episodes(self, rows: list[dict[str, Any]]) -> None:
        path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(rows), path)

    def _write_tasks(self, instructions: list[str]) -> None:
        # pandas' own layout (LeRobot reads this file with pd.read_parquet and looks tasks up
        # in the index), written without pandas: the index column plus pandas' schema note.
        table = pa.table({"task_index": pa.array(range(len(instructions)), pa.int64()),
                          "task": pa.array(instructions, pa.string())})
        pandas_meta = {
            "index_columns": ["task"],
            "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                 "numpy_type": "int64", "metadata": None},
                {"name": "task", "field_name": "task", "pandas_type": "unicode",
                 "numpy_type": "object", "metadata": None}],
            "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.3",
        }
        table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
        pq.write_table(table, self.root / "meta" / "tasks.parquet")


class _VideoFiles:
    """The open video file of the current data file index, and the frames already in it."""

    def __init__(self, writer: _Writer) -> None:
        self.owner = writer
        self.sim = Simulation(writer.task, sensors=False)
        options = writer.video
        assert options is not None
        self.renderer = FrameRenderer(self.sim.model, width=options.width,
                                      height=options.height, camera=options.camera)
        self.files = 0
        self.writer: VideoWriter | None = None
        self.frames = 0
        self.next_file(0)

    def next_file(self, file_index: int) -> None:
        self._finish()
        path = self.owner.root / VIDEO_PATH.format(
            video_key=self.owner.video_key, chunk_index=file_index // CHUNKS_SIZE,
            file_index=file_index % CHUNKS_SIZE)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = VideoWriter(path, self.owner.fps).__enter__()
        self.frames = 0

    def append(self, traj: Trajectory) -> tuple[int, dict[str, np.ndarray]]:
        """Draw one episode's frames (one a step) into the file: (its first frame, its stats)."""
        assert self.writer is not None
        drawn, _ = drawable(self.owner.task, traj)
        self.sim.reset(drawn.init_state)
        start = self.frames
        sample_every = max(1, traj.length // _IMAGE_STAT_FRAMES)
        sampled = []
        for t in range(traj.length):
            self.sim.data.qpos[:] = drawn.qpos[t]
            self.sim.data.qvel[:] = drawn.qvel[t]
            mujoco.mj_forward(self.sim.model, self.sim.data)
            frame = self.renderer.render(self.sim.data)
            self.writer.write(frame)
            if t % sample_every == 0:
                sampled.append(frame)
        self.frames += traj.length
        return start, _image_stats(np.stack(sampled))

    def _finish(self) -> None:
        if self.writer is not None:
            self.writer.__exit__(None, None, None)
            # Written through a private temporary file: readable like the Parquet files.
            os.chmod(self.writer.path, 0o644)
            self.files += 1
            self.writer = None

    def close(self) -> None:
        self._finish()
        self.renderer.close()


def _stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """One feature's statistics over frames (axis 0), LeRobot's keys."""
    x = values.astype(np.float64).reshape(len(values), -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0),
           "count": np.array([len(x)])}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(x, q, axis=0)
    return out


def _image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics of (N, H, W, 3) uint8 frames in [0, 1], shaped (3, 1, 1) as
    LeRobot's image statistics; count is the frames sampled. Like LeRobot's, over frames
    downsampled to about 100 pixels a side (the quantiles sort every value)."""
    stride = max(1, max(frames.shape[1:3]) // 100)
    frames = frames[:, ::stride, ::stride]
    x = frames.astype(np.float64).transpose(3, 0, 1, 2).reshape(3, -1) / 255.0
    out = {"min": x.min(1), "max": x.max(1), "mean": x.mean(1), "std": x.std(1)}
    shaped = {k: v.reshape(3, 1, 1) for k, v in out.items()}
    for q in QUANTILES:
        shaped[f"q{round(q * 100):02d}"] = np.quantile(x, q, axis=1).reshape(3, 1, 1)
    shaped["count"] = np.array([len(frames)])
    return shaped


def _aggregate(per_episode: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, Any]:
    """The dataset's statistics from its episodes' (LeRobot's aggregate_stats): min of mins,
    max of maxes, count-weighted mean and pooled variance; quantiles count-weighted means
    (LeRobot's approximation too)."""
    out: dict[str, Any] = {}
    for name in per_episode[0]:
        parts = [ep[name] for ep in per_episode]
        counts = np.array([float(p["count"][0]) for p in parts])
        weights = counts.reshape(-1, *([1] * np.ndim(parts[0]["mean"]))) / counts.sum()
        means = np.stack([p["mean"] for p in parts])
        mean = (weights * means).sum(0)
        variances = np.stack([p["std"] ** 2 for p in parts])
        variance = (weights * (variances + (means - mean) ** 2)).sum(0)
        stats = {"min": np.stack([p["min"] for p in parts]).min(0),
                 "max": np.stack([p["max"] for p in parts]).max(0),
                 "mean": mean, "std": np.sqrt(variance), "count": np.array([int(counts.sum())])}
        for key in parts[0]:
            if key.startswith("q"):
                stats[key] = (weights * np.stack([p[key] for p in parts])).sum(0)
        out[name] = {k: np.asarray(v).tolist() for k, v in stats.items()}
    return out


__all__ = [
    "CODEBASE_VERSION",
    "INSTRUCTIONS",
    "STUDIO_CAMERA",
    "LeRobotExport",
    "RenderOptions",
    "control_rate",
    "dataset_zip",
    "write_dataset",
]
