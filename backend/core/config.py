"""Settings of a DexStudio process (API server, worker, CLI), from the environment and flags.

Environment variables are prefixed `DEXSTUDIO_` (e.g. `DEXSTUDIO_DB`, `DEXSTUDIO_PORT`); CLI
flags override them (`Settings(**flag_values)`). Paths are relative to the working directory
unless absolute.
"""

from __future__ import annotations

import importlib.util
import os
from functools import cache
from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


@cache
def frontend_dir() -> Path:
    """Where the browser assets are: `DEXSTUDIO_FRONTEND` if set, else the installed
    `dexstudio_frontend` package (the repository's `frontend/` folder, shipped in the wheel
    with its npm assets; an editable install maps it onto the checkout). Resolved once per
    process, by the routes that serve files (a worker never asks)."""
    override = os.environ.get("DEXSTUDIO_FRONTEND")
    if override:
        return Path(override).resolve()
    spec = importlib.util.find_spec("dexstudio_frontend")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("the dexstudio_frontend package is not installed; reinstall "
                           "dexstudio or set DEXSTUDIO_FRONTEND to a frontend/ folder")
    return Path(next(iter(spec.submodule_search_locations))).resolve()


def docs_site_dir() -> Path:
    """Where the built docs site is (`make docs`; served at /guide): `DEXSTUDIO_DOCS_SITE` if
    set, else `site/` in the repository beside the `backend` package."""
    override = os.environ.get("DEXSTUDIO_DOCS_SITE")
    if override:
        return Path(override).resolve()
    return Path(__file__).resolve().parents[2] / "site"


def experiments_dir() -> Path:
    """Where the shipped experiment files are: `DEXSTUDIO_EXPERIMENTS` if set, else the
    repository's `experiments/` folder beside the `backend` package (a checkout or an
    editable install; an installed wheel has none unless the variable points at one)."""
    override = os.environ.get("DEXSTUDIO_EXPERIMENTS")
    if override:
        return Path(override).resolve()
    return Path(__file__).resolve().parents[2] / "experiments"


class Settings(BaseSettings):
    """Process settings; one instance per process, built once at start-up."""

    model_config = SettingsConfigDict(env_prefix="DEXSTUDIO_", extra="ignore")

    db: Path = Field(default=Path("demos_db/dexstudio.sqlite"),
                     description="SQLite database file (created with its folder if missing).")
    artifacts: Path | None = Field(
        default=None,
        description="Folder for run checkpoints and policies (default: `<db folder>/artifacts`).")
    host: str = Field(default="127.0.0.1", description="Interface the API server binds.")
    port: int = Field(default=8000, ge=1, le=65535, description="Port of the API server.")
    workers: int = Field(default=1, ge=0, le=64,
                         description="Local worker processes started with the API (`serve`).")
    worker_nice: int = Field(
        default=10, ge=0, le=19,
        description="CPU niceness of the local workers `serve` starts: training yields the "
                    "cores to the studio and the API (a run beside the studio delayed its "
                    "scene from ~2 s to 8-9 s at 0).")
    worker_concurrency: int = Field(default=1, ge=1, le=16,
                                    description="Runs each worker process executes at once.")
    sampler_threads: int = Field(default=2, ge=1, le=64,
                                 description="Threads of the batched sampler in a training run.")
    max_upload_mb: float = Field(default=64.0, gt=0, le=4096,
                                 description="Largest accepted upload (demos, keypoint files).")
    lease_seconds: float = Field(default=30.0, gt=0.5, le=3600,
                                 description="A running run whose heartbeat is older is reclaimed.")
    heartbeat_seconds: float = Field(default=5.0, gt=0.05, le=600,
                                     description="How often a worker renews its runs' leases.")
    auth: bool = Field(default=True, description="Require API tokens (turn off only for local demos).")
    viser_port: int = Field(default=0, ge=0, le=65535,
                            description="Port of the embedded viser server (0: pick a free one).")
    max_studio_sessions: int = Field(default=8, ge=1, le=256,
                                     description="Concurrent studio sessions allowed.")
    max_studio_sessions_per_token: int = Field(
        default=4, ge=1, le=256,
        description="Concurrent studio sessions one token may have (several tabs, not all of "
                    "the server's).")
    # A thesis sweep is tens of runs (the shipped Table 5.1 experiment queues 68), and a
    # queued run is a row until a worker takes it; the cap stops a runaway script, not a sweep.
    max_queued_runs_per_token: int = Field(default=256, ge=1, le=10_000,
                                           description="Queued runs one token may have at once.")
    studio_idle_timeout_s: float = Field(
        default=30.0, gt=0, le=86_400,
        description="A studio session with no page or keypoint socket attached for this long "
                    "is closed and its unsaved episode dropped.")
    studio_reap_period_s: float = Field(default=2.0, gt=0, le=3600,
                                        description="How often idle studio sessions are looked for.")
    keypoint_rate_limit_hz: float = Field(default=240.0, gt=0, le=10_000,
                                          description="Keypoint messages per second per session.")
    busy_timeout_s: float = Field(
        default=30.0, gt=0, le=3600,
        description="How long a database write waits for another process's write lock (it is "
                    "tried 4 times); then the API answers 503 naming the locked database.")

    run_video_episodes: int = Field(
        default=2, ge=0, le=20,
        description="Evaluation episodes of a finished run's final policy that its worker "
                    "renders into the run's video (0: no video).")
    video_size: str = Field(default="320x240", pattern=r"^\d{2,4}x\d{2,4}$",
                            description="Frame size (WIDTHxHEIGHT, even numbers) of run and "
                                        "demo videos.")
    video_fps: float = Field(default=50.0, gt=0, le=100,
                             description="Frames per second of run and demo videos (a frame "
                                         "every round(100 / fps) control steps, real time).")
    video_camera: str = Field(default="studio",
                              description="Camera of run and demo videos: studio (the studio's "
                                          "default view) or a task camera (fixed, vil_camera).")

    @property
    def artifacts_dir(self) -> Path:
        return self.artifacts if self.artifacts is not None else self.db.parent / "artifacts"
