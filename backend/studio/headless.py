"""A minimal viser protocol client without a browser, for tests and the studio benchmark.

It connects like viser's web client (subprotocol `viser-v<version>`), sends one viewer-camera
message (viser registers a client, and runs `on_client_connect`, only after the first camera
message), and decodes the server's batches: 16-byte header (decompressed and compressed sizes),
zstd-compressed msgpack `{"messages": [...], "timestampSec": perf_counter at send}`, then raw
binary buffers (not decoded here; meshes and point clouds are not needed by the callers).

Must not import FastAPI.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import msgspec
import viser
import zstandard
from viser import _messages

_ZSTD = zstandard.ZstdDecompressor()


def subprotocol() -> str:
    return f"viser-v{viser.__version__}"


def camera_message() -> bytes:
    """A viewer-camera message as viser's client sends it (msgpack of the message dict)."""
    message = _messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.4, -1.0, 0.8), fov=1.0, near=0.01, far=100.0,
        image_height=480, image_width=640, look_at=(0.0, 0.0, 0.1),
        up_direction=(0.0, 0.0, 1.0))
    return msgspec.msgpack.encode(message.as_serializable_dict())


@dataclass
class Batch:
    """One decoded server → client batch."""

    messages: list[dict[str, Any]]
    server_time: float  # the server's perf_counter when it encoded the batch
    received: float  # our perf_counter when it arrived (same clock on one machine)


def decode_batch(payload: bytes, received: float | None = None) -> Batch:
    inner_size = int.from_bytes(payload[0:8], "little")
    compressed_size = int.from_bytes(payload[8:16], "little")
    inner = _ZSTD.decompress(payload[16:16 + compressed_size], max_output_size=inner_size)
    body = msgspec.msgpack.decode(inner)
    return Batch(messages=list(body.get("messages", ())),
                 server_time=float(body.get("timestampSec", 0.0)),
                 received=time.perf_counter() if received is None else received)


@dataclass
class SceneState:
    """What a headless client knows of its scene: node names created, latest positions."""

    nodes: set[str] = field(default_factory=set)
    positions: dict[str, tuple[float, float, float]] = field(default_factory=dict)

    def apply(self, batch: Batch) -> None:
        for message in batch.messages:
            kind = message.get("type", "")
            name = message.get("name")
            if not isinstance(name, str):
                continue
            if kind == "RemoveSceneNodeMessage":
                self.nodes.discard(name)
            elif kind == "SetPositionMessage":
                self.positions[name] = tuple(message["position"])  # type: ignore[assignment]
            elif kind.endswith("Message") and "props" in message:
                self.nodes.add(name)
