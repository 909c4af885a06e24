"""Demo videos for the dashboard: rendered on demand, cached on disk beside the run artifacts.

Why on demand and not at save time: demos are saved by many paths (studio, imports of 25 at
once, `demos generate`, `demos replay --save`), and a 200-step video takes seconds of
software rendering; an import would take minutes. A demo's arrays never change after it is
saved, so the first view renders the video and later views read the file.

The cache file's name holds the demo's id, the SHA-256 of its stored arrays (a deleted demo's
id reused by a new demo cannot serve the old video), the camera, size and frame rate, and
`RENDER_VERSION` (bump it when the drawing changes). Files are written under a temporary
name and renamed (backend/sim/video.py), so concurrent requests and a crash mid-render never
serve half a video; one lock per file keeps two requests from rendering the same video twice.
Files of deleted demos are not pruned: delete `<artifacts>/videos/` to reclaim the space.
"""

from __future__ import annotations

import json
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from backend.store import Store

if TYPE_CHECKING:  # MuJoCo is imported when a video is rendered, not at app import
    from backend.sim.render import RenderOptions

RENDER_VERSION = 1


@dataclass
class DemoVideo:
    """A rendered demo video file and its description (frames, fps, size, camera, source)."""

    path: Path
    info: dict[str, Any]


class DemoVideoCache:
    """Rendered demo videos under one folder (`<artifacts>/videos`)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self._locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()

    def _lock(self, key: str) -> threading.Lock:
        with self._guard:
            return self._locks.setdefault(key, threading.Lock())

    def path(self, demo_id: int, digest: str, options: RenderOptions) -> Path:
        return self.folder / (f"demo-{demo_id}-{digest[:16]}-{options.camera}-{options.size}-"
                              f"{options.fps:g}fps-v{RENDER_VERSION}.webm")

    def get(self, store: Store, demo_id: int, options: RenderOptions) -> DemoVideo:
        """The demo's video, rendered now if it is not cached (NotFound for a missing demo,
        RenderError/RenderOptionError if it cannot be drawn)."""
        from backend.sim.render import RenderOptionError, camera_names, render_video
        from backend.sim.tasks import load

        record = store.demos.get(demo_id)
        task = load(record.task, control=record.control_mode)  # a replay needs its servos
        # Checked before the camera goes into a file name.
        if options.camera not in camera_names(task.model):
            raise RenderOptionError(f"unknown camera {options.camera!r}; this task has "
                                    f"{', '.join(camera_names(task.model))}")
        digest = store.demos.digests([demo_id])[demo_id]
        path = self.path(demo_id, digest, options)
        described = path.with_suffix(".json")
        with self._lock(path.name):
            if path.is_file() and described.is_file():
                return DemoVideo(path, json.loads(described.read_text()))
            video = render_video(task, [store.demos.load(demo_id)], path, options)
            info = {**video.to_dict(), "demo_id": demo_id, "source": video.sources[0]}
            info.pop("path")
            tmp = described.with_suffix(f".json.{os.getpid()}.tmp")
            tmp.write_text(json.dumps(info))
            os.replace(tmp, described)
        return DemoVideo(path, info)
