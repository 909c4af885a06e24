"""Video files from RGB frames with OpenCV (`opencv-python-headless` and the FFmpeg inside it).

The container follows the file's extension:

| extension | codec (fourcc) | plays in |
|---|---|---|
| `.webm` | VP8 (`VP80`) | Chromium's `<video>` (the dashboard), Firefox, VLC, mpv |
| `.mp4` | MPEG-4 part 2 (`mp4v`) | desktop players; **not** Chromium (no H.264 encoder in the wheel) |
| `.avi` | Motion JPEG (`MJPG`) | desktop players, frame-exact for analysis; not browsers |

Checked with opencv-python-headless 5.1.0 and Debian's Chromium 156: VP8 and VP9 WebM play
(VP8 encodes about 5× faster), `mp4v` MP4 and MJPEG AVI give MEDIA_ERR_SRC_NOT_SUPPORTED,
and the wheel's only H.264 encoder (`h264_v4l2m2m`) needs a hardware device. A file is
written under a temporary name and renamed when complete, so a failure never leaves half a
video in place of a good one. Must not import MuJoCo, torch, FastAPI or the store.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path
from types import TracebackType

import numpy as np

#: extension → (fourcc, media type)
VIDEO_FORMATS: dict[str, tuple[str, str]] = {
    ".webm": ("VP80", "video/webm"),
    ".mp4": ("mp4v", "video/mp4"),
    ".avi": ("MJPG", "video/x-msvideo"),
}


class VideoError(RuntimeError):
    """A video that cannot be written (unknown extension, encoder missing, no frames)."""


def video_format(path: str | Path) -> tuple[str, str]:
    """(fourcc, media type) for a file name; VideoError naming the extension otherwise."""
    suffix = Path(path).suffix.lower()
    if suffix not in VIDEO_FORMATS:
        raise VideoError(f"unknown video extension {suffix or '(none)'!r} in {str(path)!r}; "
                         f"expected one of {', '.join(VIDEO_FORMATS)}")
    return VIDEO_FORMATS[suffix]


class VideoWriter:
    """Frames in, a finished file out: `with VideoWriter(path, fps) as w: w.write(rgb)`.

    The encoder opens at the first frame (its size fixes the video's); leaving the block
    with an exception deletes the partial file and keeps whatever `path` held before.
    """

    def __init__(self, path: str | Path, fps: float) -> None:
        self.path = Path(path)
        self.fourcc, self.media_type = video_format(self.path)
        if not 0 < fps <= 240:
            raise VideoError(f"fps must be in (0, 240], got {fps}")
        self.fps = float(fps)
        self.frames = 0
        self.size: tuple[int, int] | None = None
        self._writer = None
        self._tmp: str | None = None

    def __enter__(self) -> VideoWriter:
        return self

    def _open(self, width: int, height: int) -> None:
        import cv2

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, self._tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.stem}.",
                                         suffix=self.path.suffix)
        os.close(fd)
        self._writer = cv2.VideoWriter(self._tmp, cv2.VideoWriter_fourcc(*self.fourcc),
                                       self.fps, (width, height))
        if not self._writer.isOpened():
            raise VideoError(f"OpenCV {cv2.__version__} cannot encode {self.fourcc} into "
                             f"{self.path.suffix} (its FFmpeg lacks the encoder)")
        self.size = (width, height)

    def write(self, rgb: np.ndarray) -> None:
        """Append one (H, W, 3) uint8 RGB frame (every frame must have the first one's size)."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise VideoError(f"a frame must be (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
        height, width = rgb.shape[:2]
        if self._writer is None:
            self._open(width, height)
        elif (width, height) != self.size:
            raise VideoError(f"frame {self.frames} is {width}x{height}, the video is "
                             f"{self.size[0]}x{self.size[1]}")
        self._writer.write(np.ascontiguousarray(rgb[:, :, ::-1]))  # OpenCV wants BGR
        self.frames += 1

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._writer is not None:
            self._writer.release()
        try:
            if exc_type is None and self.frames == 0:
                raise VideoError(f"no frames to write to {self.path}")
            if exc_type is None:
                os.replace(self._tmp, self.path)
                self._tmp = None
        finally:
            if self._tmp is not None and os.path.exists(self._tmp):
                os.unlink(self._tmp)


def write_video(path: str | Path, frames: Iterable[np.ndarray], fps: float) -> int:
    """Write RGB frames to `path` (format by extension); returns the number of frames."""
    with VideoWriter(path, fps) as writer:
        for frame in frames:
            writer.write(frame)
    return writer.frames


def caption(rgb: np.ndarray, text: str) -> np.ndarray:
    """The frame with `text` in its top-left corner (white on a dark band), in place."""
    import cv2

    height = rgb.shape[0]
    scale = max(0.35, height / 480)
    thickness = 1 if height < 400 else 2
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    cv2.rectangle(rgb, (0, 0), (w + 8, h + base + 8), (20, 20, 20), -1)
    cv2.putText(rgb, text, (4, h + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255),
                thickness, cv2.LINE_AA)
    return rgb
