"""Offscreen rendering and video encoding speed (what demo and run videos cost without a GPU).

For each size: a relocate episode of random actions is drawn from the studio camera with the
product's renderer (shadows off) and once with MuJoCo's default shadows, and the frames are
encoded as WebM/VP8 (what the dashboard plays) and MJPEG AVI. Reports frames per second of
rendering alone, of encoding alone, and the renderer's start-up (OpenGL context + model
upload). The back-end is whatever backend/core/gl.py chose (EGL with Mesa's llvmpipe here).

    python benchmarks/render.py [--sizes 160x120,320x240,640x480] [--frames 100]

Last line JSON: {"gl": ..., "sizes": {"320x240": {"render_fps", "render_fps_shadows",
"encode_fps_webm", "encode_fps_avi", "startup_s"}, ...}}.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# DexStudio before MuJoCo: `import backend` chooses MUJOCO_GL, which MuJoCo reads at import.
from backend.sim.env import Simulation  # noqa: E402, I001

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from backend.sim.render import FrameRenderer, parse_size  # noqa: E402
from backend.sim.tasks import load  # noqa: E402
from backend.sim.video import write_video  # noqa: E402


def states(frames: int) -> tuple[Simulation, list[tuple[np.ndarray, np.ndarray]]]:
    task = load("relocate", horizon=frames)
    sim = Simulation(task, sensors=False)
    rng = np.random.default_rng(0)
    sim.reset(task.sample_initial_state(rng))
    out = []
    for _ in range(frames):
        out.append((sim.data.qpos.copy(), sim.data.qvel.copy()))
        sim.apply(rng.uniform(-1, 1, task.act_dim))
    return sim, out


def render_all(sim: Simulation, trajectory, renderer: FrameRenderer) -> tuple[list, float]:
    frames = []
    start = time.perf_counter()
    for qpos, qvel in trajectory:
        sim.data.qpos[:], sim.data.qvel[:] = qpos, qvel
        mujoco.mj_forward(sim.model, sim.data)
        frames.append(renderer.render(sim.data))
    return frames, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="160x120,320x240,640x480")
    parser.add_argument("--frames", type=int, default=100)
    args = parser.parse_args()
    sim, trajectory = states(args.frames)
    results = {}
    for size in args.sizes.split(","):
        width, height = parse_size(size)
        start = time.perf_counter()
        renderer = FrameRenderer(sim.model, width=width, height=height)
        startup = time.perf_counter() - start
        renderer.render(sim.data)  # first frame: shaders and textures
        frames, seconds = render_all(sim, trajectory, renderer)
        renderer._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = True
        _, shadow_seconds = render_all(sim, trajectory, renderer)
        renderer.close()
        encode = {}
        with tempfile.TemporaryDirectory() as folder:
            for suffix in (".webm", ".avi"):
                start = time.perf_counter()
                write_video(Path(folder) / f"v{suffix}", frames, fps=50)
                encode[suffix] = time.perf_counter() - start
        results[size] = {"render_fps": round(args.frames / seconds, 1),
                         "render_fps_shadows": round(args.frames / shadow_seconds, 1),
                         "encode_fps_webm": round(args.frames / encode[".webm"], 1),
                         "encode_fps_avi": round(args.frames / encode[".avi"], 1),
                         "startup_s": round(startup, 3)}
        print(f"{size}: {results[size]}", flush=True)
    print(json.dumps({"gl": os.environ.get("MUJOCO_GL"), "frames": args.frames,
                      "sizes": results}))


if __name__ == "__main__":
    main()
