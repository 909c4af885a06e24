"""Offscreen rendering and video files: the GL back-end choice, cameras and sizes, frames of
recorded and replayed trajectories, OpenCV encoding per extension, atomic writes."""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from backend.core.gl import choose_gl_backend
from backend.sim.render import (
    FrameRenderer,
    RenderError,
    RenderOptionError,
    RenderOptions,
    camera_names,
    parse_size,
    render_video,
)
from backend.sim.sampler import SerialSampler
from backend.sim.tasks import load
from backend.sim.video import VideoError, write_video
from tests.helpers.server import REPO


def read_frames(path) -> list[np.ndarray]:
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    return frames


def random_policy(act_dim: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return lambda obs, noise: rng.uniform(-1, 1, (len(obs), act_dim))


@pytest.fixture(scope="module")
def relocate_episode():
    task = load("relocate", horizon=20)
    (traj,) = SerialSampler(task).sample(random_policy(task.act_dim), 1, seed=0,
                                         deterministic=True)
    return task, traj


# ---------------------------------------------------------------- GL back-end
def test_gl_choice_respects_the_user_and_a_mujoco_imported_first():
    env = {"MUJOCO_GL": "glfw"}
    assert choose_gl_backend(env) == "glfw" and env == {"MUJOCO_GL": "glfw"}
    env = {}
    # This test process imported MuJoCo long ago: choosing now would change nothing.
    assert "mujoco" in sys.modules and choose_gl_backend(env) is None and env == {}


def _python(code: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                          timeout=120, env=env)


def test_fresh_process_renders_headless_without_mujoco_gl_set():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM",
                                                           "DISPLAY")}
    proc = _python("import os, backend.sim.env as e\n"
                   "env = e.AdroitEnv('door', render_mode='rgb_array', width=32, height=24)\n"
                   "env.reset(seed=0)\n"
                   "print(os.environ['MUJOCO_GL'], env.render().shape)", env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["egl", "(24,", "32,", "3)"]


def test_mujoco_imported_first_keeps_working_and_render_says_how_to_fix():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM",
                                                           "DISPLAY")}
    proc = _python("import mujoco\n"  # before DexStudio: MuJoCo picked GLFW, no display here
                   "import numpy as np\n"
                   "from backend.sim.env import AdroitEnv\n"
                   "from backend.sim.render import RenderError\n"
                   "env = AdroitEnv('relocate', render_mode='rgb_array')\n"
                   "env.reset(seed=0); env.step(np.zeros(30))  # simulation unaffected\n"
                   "try:\n    env.render()\nexcept RenderError as exc:\n    print(exc)\n", env)
    assert proc.returncode == 0, proc.stderr
    assert "MUJOCO_GL unset" in proc.stdout and "libegl1" in proc.stdout
    assert "before mujoco is imported" in proc.stdout


# ---------------------------------------------------------------- options
def test_sizes_cameras_and_rates_are_checked_by_name():
    assert parse_size("320x240") == (320, 240) and parse_size(" 64X48 ") == (64, 48)
    for bad in ("320", "axb", "320x240x3", ""):
        with pytest.raises(RenderOptionError, match=repr(bad).replace("\\", "\\\\")):
            parse_size(bad)
    with pytest.raises(RenderOptionError, match=r"width .* got 321"):
        RenderOptions(width=321)
    with pytest.raises(RenderOptionError, match=r"height .* got 4000"):
        RenderOptions.from_text(size="320x4000")
    with pytest.raises(RenderOptionError, match=r"fps .* got 500"):
        RenderOptions(fps=500)
    task = load("pen")
    assert camera_names(task.model)[:3] == ("studio", "fixed", "vil_camera")
    assert "view_1" in camera_names(task.model)
    with pytest.raises(RenderOptionError, match=r"'overhead'.*studio, fixed, vil_camera"):
        FrameRenderer(task.new_model(), camera="overhead")


def test_frames_above_the_models_offscreen_buffer(relocate_episode):
    task, _ = relocate_episode
    model = task.new_model()
    import mujoco

    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with FrameRenderer(model, width=800, height=600, camera="fixed") as renderer:
        frame = renderer.render(data)
    assert frame.shape == (600, 800, 3) and frame.std() > 10


# ---------------------------------------------------------------- videos
@pytest.mark.parametrize("suffix", [".webm", ".mp4", ".avi"])
def test_every_extension_gives_a_video_opencv_reads_back(tmp_path, suffix):
    ramp = np.linspace(0, 255, 64, dtype=np.uint8)
    frames = [np.stack([np.roll(np.tile(ramp, (48, 1)), 4 * i, axis=1)] * 3, axis=2)
              for i in range(12)]
    path = tmp_path / f"ramp{suffix}"
    assert write_video(path, frames, fps=25) == 12
    back = read_frames(path)
    assert len(back) == 12 and back[0].shape == (48, 64, 3)
    assert back[5].std() > 30


def test_a_failed_write_keeps_the_previous_file(tmp_path):
    path = tmp_path / "keep.webm"
    good = [np.full((32, 32, 3), 200, np.uint8)] * 3
    write_video(path, good, fps=10)
    before = path.read_bytes()
    with pytest.raises(VideoError, match="frame 2 is 16x16"):
        write_video(path, [*good[:2], np.zeros((16, 16, 3), np.uint8)], fps=10)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.webm"]  # no temporary left
    with pytest.raises(VideoError, match=r"'\.gif'"):
        write_video(tmp_path / "x.gif", good, fps=10)


def test_recorded_and_replayed_trajectories_render_the_same_states(tmp_path, relocate_episode):
    task, traj = relocate_episode
    options = RenderOptions(width=64, height=48, fps=50)
    info = render_video(task, [traj], tmp_path / "recorded.webm", options, captions=["ep 1"])
    assert (info.frames, info.fps, info.stride, info.sources) == (10, 50.0, 2, ["recorded"])
    without_states = type(traj)(task=traj.task, observations=traj.observations,
                                actions=traj.actions, rewards=traj.rewards,
                                init_state=traj.init_state)
    replayed = render_video(task, [without_states, traj], tmp_path / "two.avi", options)
    assert replayed.sources == ["replayed", "recorded"] and replayed.frames == 20
    frames = read_frames(tmp_path / "two.avi")
    assert len(frames) == 20
    # Open-loop replay of the same actions from the same state is the same episode.
    assert np.abs(frames[3].astype(int) - frames[13].astype(int)).mean() < 3
    assert frames[0].std() > 10


def test_frame_rate_sets_the_stride_for_real_time_playback(tmp_path, relocate_episode):
    task, traj = relocate_episode
    info = render_video(task, [traj], tmp_path / "slow.webm",
                        RenderOptions(width=32, height=24, fps=30))
    assert info.stride == 3 and info.fps == pytest.approx(100 / 3)
    assert info.frames == math.ceil(traj.length / 3) == len(read_frames(tmp_path / "slow.webm"))


def test_a_trajectory_without_initial_state_is_refused(tmp_path, relocate_episode):
    task, traj = relocate_episode
    bare = type(traj)(task=traj.task, observations=traj.observations, actions=traj.actions,
                      rewards=traj.rewards, qpos=traj.qpos, qvel=traj.qvel)
    with pytest.raises(RenderError, match="no initial state"):
        render_video(task, [bare], tmp_path / "x.webm")
    assert not (tmp_path / "x.webm").exists()


def test_the_installed_gl_packages_are_the_ones_a_render_loads():
    """make install / the Dockerfile install GL_PACKAGES; each is loaded by a real render
    (their own dependencies come with them), and the Dockerfile names the same ones."""
    makefile = (REPO / "Makefile").read_text()
    packages = re.search(r"^GL_PACKAGES := (.+)$", makefile, flags=re.M).group(1).split()
    dockerfile = (REPO / "Dockerfile").read_text()
    assert all(f" {p} " in dockerfile.replace("\\\n", " ") for p in packages), packages
    if shutil.which("dpkg") is None:
        pytest.skip("not a Debian system")
    proc = _python("import backend.sim.env as e\n"
                   "env = e.AdroitEnv('door', render_mode='rgb_array', width=32, height=24)\n"
                   "env.reset(seed=0); env.render()\n"
                   "print('\\n'.join(sorted({l.split()[-1] for l in open('/proc/self/maps')"
                   " if '.so' in l})))", {**os.environ, "MUJOCO_GL": "egl"})
    assert proc.returncode == 0, proc.stderr
    libraries = [os.path.realpath(p) for p in proc.stdout.split() if "site-packages" not in p]
    owners = subprocess.run(["dpkg", "-S", *libraries], capture_output=True, text=True).stdout
    loaded = {line.split(":")[0] for line in owners.splitlines()}
    assert set(packages) <= loaded, set(packages) - loaded
