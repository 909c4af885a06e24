"""Offscreen frames of a task's simulation from a named camera, and videos of trajectories.

`FrameRenderer` wraps `mujoco.Renderer` (offscreen, through the back-end that
backend/core/gl.py chose: EGL with Mesa's software driver on a machine without a GPU).
Cameras: `studio`, the studio's default view (its position, look-at point and field of view,
backend/sim/constants.py), and the task's own MJCF cameras (`fixed`, `vil_camera`; pen also
`view_1`…`view_5`). Shadows are off: with Mesa's software rasteriser they cost about 55 of
the 70 ms a 320×240 frame takes with them.

`render_video` draws trajectories (a demo, a policy's evaluation episodes) from their stored
initial state and per-step joint positions and velocities, so a video shows exactly the
recorded states; a demo without joint positions (e.g. the DAPG human door pickle) is
re-simulated from its recorded actions first, and the result says so (`source`). Frames are
taken every `stride` control steps and played at control rate / stride, i.e. in real time.
Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from types import TracebackType

import mujoco
import numpy as np

from backend.core.gl import missing_packages_hint
from backend.core.trajectory import Trajectory
from backend.sim import constants as C
from backend.sim.env import Simulation
from backend.sim.replay import replay
from backend.sim.tasks import Task
from backend.sim.video import VideoWriter, caption

STUDIO_CAMERA = "studio"
MAX_WIDTH, MAX_HEIGHT = 1920, 1088


class RenderError(RuntimeError):
    """A render that cannot happen (no OpenGL context, nothing to draw, bad options)."""


class RenderOptionError(RenderError, ValueError):
    """A bad camera, size or frame rate (the message names the value)."""


def parse_size(text: str) -> tuple[int, int]:
    """`"320x240"` → (320, 240); RenderOptionError naming the text otherwise."""
    match = re.fullmatch(r"\s*(\d{1,5})\s*[xX×]\s*(\d{1,5})\s*", str(text))
    if not match:
        raise RenderOptionError(f"bad size {text!r}: expected WIDTHxHEIGHT, e.g. 320x240")
    return int(match.group(1)), int(match.group(2))


@dataclass(frozen=True)
class RenderOptions:
    """How to draw a video: camera, frame size, frame rate."""

    camera: str = STUDIO_CAMERA
    """`studio` (the studio's default view) or one of the task's MJCF cameras."""
    width: int = 320
    """Frame width in pixels: even, 16-1920 (VP8 stores 4:2:0 colour, halving both sides)."""
    height: int = 240
    """Frame height in pixels: even, 16-1088."""
    fps: float = 50.0
    """Frames per second of the video, at most the control rate (100 Hz): a frame is drawn
    every round(100 / fps) control steps and the video plays in real time."""

    def __post_init__(self) -> None:
        for name, value, top in (("width", self.width, MAX_WIDTH), ("height", self.height, MAX_HEIGHT)):
            if not isinstance(value, int) or not 16 <= value <= top or value % 2:
                raise RenderOptionError(f"{name} must be an even number of pixels in [16, {top}], "
                                  f"got {value!r}")
        if not (isinstance(self.fps, int | float) and 0 < self.fps <= 1 / (C.TIMESTEP * C.FRAME_SKIP)):
            raise RenderOptionError(f"fps must be in (0, 100], got {self.fps!r}")
        if not isinstance(self.camera, str) or not self.camera:
            raise RenderOptionError(f"camera must be a name, got {self.camera!r}")

    @classmethod
    def from_text(cls, *, camera: str | None = None, size: str | None = None,
                  fps: float | None = None) -> RenderOptions:
        """Options from CLI/query strings; what is None keeps its default."""
        values: dict[str, object] = {}
        if camera is not None:
            values["camera"] = camera
        if size is not None:
            values["width"], values["height"] = parse_size(size)
        if fps is not None:
            values["fps"] = fps
        return cls(**values)

    @property
    def size(self) -> str:
        return f"{self.width}x{self.height}"


def camera_names(model: mujoco.MjModel) -> tuple[str, ...]:
    """The cameras a video can use on this model: `studio`, then the MJCF's named cameras."""
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
    return (STUDIO_CAMERA, *(n for n in names if n))


def _studio_camera(model: mujoco.MjModel) -> mujoco.MjvCamera:
    position = np.asarray(C.STUDIO_CAMERA_POSITION, dtype=np.float64)
    look_at = np.asarray(C.STUDIO_CAMERA_LOOK_AT, dtype=np.float64)
    offset = position - look_at
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = look_at
    camera.distance = float(np.linalg.norm(offset))
    camera.azimuth = math.degrees(math.atan2(offset[1], offset[0]))
    camera.elevation = -math.degrees(math.asin(offset[2] / camera.distance))
    # The free camera's field of view is the model's; this model is a simulation's own copy.
    model.vis.global_.fovy = C.STUDIO_CAMERA_FOVY_DEG
    return camera


def _gl_failure(exc: BaseException) -> str:
    backend = os.environ.get("MUJOCO_GL") or "unset (GLFW: needs a display)"
    return (f"cannot create an offscreen OpenGL context (MUJOCO_GL {backend}): "
            f"{type(exc).__name__}: {exc}. To render without a display, "
            f"{missing_packages_hint()}; MUJOCO_GL must be set before mujoco is imported")


class FrameRenderer:
    """Offscreen RGB frames of one model from one camera. Create, use and close it in one
    thread: its OpenGL context is current in the thread that renders."""

    def __init__(self, model: mujoco.MjModel, *, width: int = 320, height: int = 240,
                 camera: str = STUDIO_CAMERA) -> None:
        names = camera_names(model)
        if camera not in names:
            raise RenderOptionError(f"unknown camera {camera!r}; this task has {', '.join(names)}")
        RenderOptions(camera=camera, width=width, height=height)  # validates the size
        # The offscreen buffer is sized by the model (640×480 in the Adroit MJCF).
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        self.camera_name = camera
        self.camera: mujoco.MjvCamera | str = (_studio_camera(model) if camera == STUDIO_CAMERA
                                               else camera)
        try:
            self._renderer = mujoco.Renderer(model, height=height, width=width)
        except Exception as exc:  # GL errors come as FatalError, ImportError, GLError...
            raise RenderError(_gl_failure(exc)) from exc
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """The current state of `data` as an (H, W, 3) uint8 RGB array (a new array)."""
        self._renderer.update_scene(data, self.camera)
        return self._renderer.render()

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def frame_stride(task: Task, fps: float) -> tuple[int, float]:
    """(control steps per frame, the video's frame rate) for real-time playback at ≈ fps."""
    control_hz = 1.0 / (C.TIMESTEP * task.config.frame_skip)
    stride = max(1, round(control_hz / fps))
    return stride, control_hz / stride


def drawable(task: Task, traj: Trajectory) -> tuple[Trajectory, str]:
    """(a trajectory with joint positions and velocities, "recorded" | "replayed").

    A trajectory without qpos/qvel is re-simulated from its initial state and actions."""
    if not traj.init_state:
        raise RenderError("the trajectory has no initial state (init_state): its scene "
                          "layout is unknown, so it cannot be drawn")
    if traj.qpos is None or traj.qvel is None:
        return replay(task, traj), "replayed"
    nq, nv = task.model.nq, task.model.nv
    if traj.qpos.shape[1] != nq or traj.qvel.shape[1] != nv:
        raise RenderError(f"qpos/qvel have {traj.qpos.shape[1]}/{traj.qvel.shape[1]} columns; "
                          f"task {task.name} has nq {nq}, nv {nv}")
    return traj, "recorded"


@dataclass
class VideoInfo:
    """What `render_video` wrote."""

    path: str
    media_type: str
    frames: int
    fps: float
    stride: int
    width: int
    height: int
    camera: str
    episodes: int
    sources: list[str]

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def render_video(task: Task, trajectories: list[Trajectory], path: str | Path,
                 options: RenderOptions = RenderOptions(), *,
                 captions: list[str] | None = None) -> VideoInfo:
    """Draw trajectories one after another into one video file (format by extension).

    `captions[i]`, if given, is written in the corner of trajectory i's frames. The file is
    complete or absent (a failure keeps what `path` held before)."""
    if not trajectories:
        raise RenderError("nothing to render: no trajectories")
    if captions is not None and len(captions) != len(trajectories):
        raise RenderError(f"{len(captions)} captions for {len(trajectories)} trajectories")
    prepared = [drawable(task, traj) for traj in trajectories]
    stride, fps = frame_stride(task, options.fps)
    sim = Simulation(task, sensors=False)
    with FrameRenderer(sim.model, width=options.width, height=options.height,
                       camera=options.camera) as renderer, VideoWriter(path, fps) as writer:
        for k, (traj, _) in enumerate(prepared):
            sim.reset(traj.init_state)  # the layout (object, target, door...) lives in the model
            for t in range(0, traj.length, stride):
                sim.data.qpos[:] = traj.qpos[t]
                sim.data.qvel[:] = traj.qvel[t]
                mujoco.mj_forward(sim.model, sim.data)
                frame = renderer.render(sim.data)
                writer.write(caption(frame, captions[k]) if captions else frame)
    return VideoInfo(path=str(path), media_type=writer.media_type, frames=writer.frames,
                     fps=fps, stride=stride, width=options.width, height=options.height,
                     camera=options.camera, episodes=len(prepared),
                     sources=[source for _, source in prepared])
