"""The task's 3D scene in viser: one mesh node per MuJoCo body, overlays, atomic pose updates.

`body_meshes(model)` merges each body's visual geoms (groups 0–2; the collision group 4 and
the marker group 3 are left out) into one triangle mesh in the body's frame: mesh geoms from
`model.mesh_vert` / `mesh_face`, primitives (plane, sphere, capsule, ellipsoid, cylinder, box)
built with trimesh, because viser has no capsule or ellipsoid primitive and one node per body
keeps a full pose update to ~30 messages. `StudioScene` adds those meshes to one viser scope
(a client's `client.scene`, or a server's scene in tests) and moves them every frame inside
one `atomic()` block, so a client never draws a half-updated hand. Overlays: the target
marker, the ghost of the tracked human keypoints (21 points + 20 bones), the PSO zone that
lights up while PSO is active, success feedback, and the learned-reward field (a coloured
point cloud).

Must not import FastAPI, torch or the store; viser, MuJoCo, trimesh and numpy only.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass
from functools import cache
from typing import Any, Protocol

import mujoco
import numpy as np
import trimesh

from backend.sim import constants as C

log = logging.getLogger(__name__)

VISUAL_GEOM_GROUPS = (0, 1, 2)
ROOT = "/studio"
# Infinite MuJoCo planes (size 0) are drawn as a square of this half-size, metres.
INFINITE_PLANE_HALF_SIZE = 2.0
PLANE_THICKNESS = 0.002
PSO_ZONE_RADIUS = 0.075  # DESIGN: PSO runs while the palm is within 7.5 cm of the object

# MediaPipe hand bones (parent, child), duplicated from backend.retarget.keypoints.BONES so
# that the scene needs no retargeting import; tests check that both agree.
HAND_BONES: tuple[tuple[int, int], ...] = (
    (0, 1), (0, 5), (0, 9), (0, 13), (0, 17),
    (1, 2), (2, 3), (3, 4), (5, 6), (6, 7), (7, 8), (9, 10), (10, 11), (11, 12),
    (13, 14), (14, 15), (15, 16), (17, 18), (18, 19), (19, 20),
)


PoseWriter = Callable[[np.ndarray, np.ndarray], None]


def pose_writer(node: Any) -> PoseWriter:
    """A fast `(position, wxyz) -> None` for a scene node.

    viser's public pose setters cast, validate and compare every value (~25 µs a call); a
    full hand update is ~52 of them, ~1.3 ms, paid 60 times a second per viewer. Where viser's
    internals are the ones of the pinned version (1.1), the two pose messages are queued
    directly through the node's scope (the same owner-stamping call the setters end in) and
    the handle's cached pose is kept in sync: ~0.2 ms. Otherwise the public setters are used.
    """
    impl = getattr(node, "_impl", None)
    queue = getattr(getattr(impl, "api", None), "_queue_scene_message", None)
    position = getattr(impl, "position", None)
    wxyz = getattr(impl, "wxyz", None)
    name = getattr(impl, "name", None)
    try:
        from viser import _messages
        set_position, set_orientation = _messages.SetPositionMessage, _messages.SetOrientationMessage
    except (ImportError, AttributeError):
        set_position = set_orientation = None
    if (queue is None or set_orientation is None or not isinstance(name, str)
            or not isinstance(position, np.ndarray) or not isinstance(wxyz, np.ndarray)):
        def public(pos: np.ndarray, quat: np.ndarray) -> None:
            node.position = pos
            node.wxyz = quat
        public.fast = False  # type: ignore[attr-defined]
        return public

    def fast(pos: np.ndarray, quat: np.ndarray) -> None:
        position[:] = pos
        wxyz[:] = quat
        queue(set_position(name, tuple(float(v) for v in pos)))
        queue(set_orientation(name, tuple(float(v) for v in quat)))

    fast.fast = True  # type: ignore[attr-defined]
    return fast


class SceneHost(Protocol):
    """What StudioScene draws into: a viser ClientHandle (per-client scene) or ViserServer."""

    @property
    def scene(self) -> Any: ...

    def atomic(self) -> AbstractContextManager[None]: ...


@dataclass(frozen=True)
class BodyMesh:
    """The merged visual geometry of one MuJoCo body, in the body's frame."""

    body_id: int
    name: str
    vertices: np.ndarray  # (V, 3) float32, body frame, metres
    faces: np.ndarray  # (F, 3) uint32
    color: tuple[int, int, int]  # RGB 0-255 of the body's dominant (largest-area) geom
    opacity: float | None  # None: opaque
    static: bool  # welded to the world: its pose never changes


def _quat_matrix(quat: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat.reshape(3, 3)


def _primitive(geom_type: int, size: np.ndarray) -> trimesh.Trimesh | None:
    """A trimesh for a MuJoCo primitive geom in the geom's own frame (None: not drawable)."""
    t = mujoco.mjtGeom
    if geom_type == t.mjGEOM_SPHERE:
        return trimesh.creation.icosphere(subdivisions=2, radius=float(size[0]))
    if geom_type == t.mjGEOM_CAPSULE:
        # MuJoCo capsule: radius size[0], half-length size[1] of the cylinder part along z;
        # trimesh's height is the centre-to-centre distance of the end spheres.
        return trimesh.creation.capsule(height=2.0 * float(size[1]), radius=float(size[0]),
                                        count=[12, 12])
    if geom_type == t.mjGEOM_CYLINDER:
        return trimesh.creation.cylinder(radius=float(size[0]), height=2.0 * float(size[1]),
                                         sections=20)
    if geom_type == t.mjGEOM_BOX:
        return trimesh.creation.box(extents=2.0 * np.asarray(size[:3], dtype=np.float64))
    if geom_type == t.mjGEOM_ELLIPSOID:
        sphere = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        sphere.vertices = sphere.vertices * np.asarray(size[:3], dtype=np.float64)
        return sphere
    if geom_type == t.mjGEOM_PLANE:
        half = [float(s) if s > 0 else INFINITE_PLANE_HALF_SIZE for s in size[:2]]
        slab = trimesh.creation.box(extents=(2 * half[0], 2 * half[1], PLANE_THICKNESS))
        slab.apply_translation((0.0, 0.0, -PLANE_THICKNESS / 2))  # top face at the plane
        return slab
    return None  # height fields and SDFs: not used by the Adroit tasks


def geom_mesh(model: mujoco.MjModel, geom_id: int) -> trimesh.Trimesh | None:
    """One geom as a trimesh in its body's frame (None for geom types we do not draw)."""
    geom_type = int(model.geom_type[geom_id])
    if geom_type == mujoco.mjtGeom.mjGEOM_MESH:
        mesh_id = int(model.geom_dataid[geom_id])
        v0, nv = int(model.mesh_vertadr[mesh_id]), int(model.mesh_vertnum[mesh_id])
        f0, nf = int(model.mesh_faceadr[mesh_id]), int(model.mesh_facenum[mesh_id])
        # Compiled mesh vertices are in the mesh frame; geom_pos/quat place it in the body.
        mesh = trimesh.Trimesh(vertices=model.mesh_vert[v0:v0 + nv].astype(np.float64),
                               faces=model.mesh_face[f0:f0 + nf].copy(), process=False)
    else:
        mesh = _primitive(geom_type, model.geom_size[geom_id])
        if mesh is None:
            return None
    transform = np.eye(4)
    transform[:3, :3] = _quat_matrix(model.geom_quat[geom_id])
    transform[:3, 3] = model.geom_pos[geom_id]
    mesh.apply_transform(transform)
    return mesh


def _texture_mean_rgb(model: mujoco.MjModel, tex: int) -> np.ndarray:
    start = int(model.tex_adr[tex])
    channels = int(model.tex_nchannel[tex])
    size = int(model.tex_width[tex]) * int(model.tex_height[tex]) * channels
    pixels = np.asarray(model.tex_data[start:start + size], dtype=np.float64).reshape(-1, channels)
    return pixels[:, :3].mean(axis=0) / 255.0 if channels >= 3 else np.ones(3)


def geom_rgba(model: mujoco.MjModel, geom_id: int) -> np.ndarray:
    """The colour MuJoCo draws a geom with: its material's rgba (tinted by the mean colour of
    the material's texture, since the studio draws untextured meshes) or the geom's rgba."""
    mat = int(model.geom_matid[geom_id])
    if mat < 0:
        return np.asarray(model.geom_rgba[geom_id], dtype=np.float64)
    rgba = np.asarray(model.mat_rgba[mat], dtype=np.float64).copy()
    textures = [int(t) for t in np.atleast_1d(model.mat_texid[mat]) if t >= 0]
    if textures:
        rgba[:3] *= _texture_mean_rgb(model, textures[0])
    return rgba


def visual_geoms(model: mujoco.MjModel, groups: Sequence[int] = VISUAL_GEOM_GROUPS) -> list[int]:
    """Ids of the geoms the studio draws: visual groups only, not fully transparent."""
    return [g for g in range(model.ngeom)
            if int(model.geom_group[g]) in groups and int(model.geom_group[g]) != C.COLLISION_GEOM_GROUP
            and geom_rgba(model, g)[3] > 0.0]


def body_meshes(model: mujoco.MjModel, groups: Sequence[int] = VISUAL_GEOM_GROUPS
                ) -> list[BodyMesh]:
    """Merge each body's visual geoms into one mesh; bodies without visual geoms are skipped."""
    by_body: dict[int, list[int]] = {}
    for g in visual_geoms(model, groups):
        by_body.setdefault(int(model.geom_bodyid[g]), []).append(g)
    out = []
    for body, geoms in sorted(by_body.items()):
        parts, weights, colors = [], [], []
        for g in geoms:
            mesh = geom_mesh(model, g)
            if mesh is None or len(mesh.faces) == 0:
                continue
            parts.append(mesh)
            weights.append(float(mesh.area))
            colors.append(geom_rgba(model, g))
        if not parts:
            continue
        merged = trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
        rgba = colors[int(np.argmax(weights))]
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body) or f"body{body}"
        out.append(BodyMesh(
            body_id=body, name=name,
            vertices=np.asarray(merged.vertices, dtype=np.float32),
            faces=np.asarray(merged.faces, dtype=np.uint32),
            color=tuple(round(255 * float(c)) for c in rgba[:3]),  # type: ignore[arg-type]
            opacity=None if rgba[3] >= 0.999 else float(rgba[3]),
            static=body == 0 or int(model.body_weldid[body]) == 0))
    return out


@cache
def task_body_meshes(task_name: str) -> tuple[BodyMesh, ...]:
    """Body meshes of a task's pristine model (geometry does not change with the layout)."""
    from backend.sim.tasks import load

    return tuple(body_meshes(load(task_name).model))


# ------------------------------------------------------------------ colours
_VIRIDIS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98],
                     [253, 231, 37]], dtype=np.float64)


def colormap(values: np.ndarray, low: float | None = None, high: float | None = None
             ) -> np.ndarray:
    """Values (N,) → viridis-like RGB (N, 3) uint8; low/high default to the data range."""
    v = np.asarray(values, dtype=np.float64)
    lo = float(np.nanmin(v)) if low is None else low
    hi = float(np.nanmax(v)) if high is None else high
    x = np.clip((v - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.full_like(v, 0.5)
    x = np.nan_to_num(x, nan=0.0) * (len(_VIRIDIS) - 1)
    i = np.minimum(x.astype(int), len(_VIRIDIS) - 2)
    frac = (x - i)[:, None]
    rgb = _VIRIDIS[i] * (1.0 - frac) + _VIRIDIS[i + 1] * frac
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8)


TARGET_COLOR = (40, 200, 60)
TARGET_DONE_COLOR = (255, 215, 0)
GHOST_COLOR = (255, 90, 200)
GHOST_LOW_CONFIDENCE_COLOR = (150, 150, 150)  # a grey ghost: the tracker is unsure
PSO_COLOR = (255, 140, 0)


@dataclass
class Overlay:
    """Per-frame state of the overlays, set by the session."""

    target: np.ndarray | None = None  # (3,) world position of the task's target, if any
    goal: bool = False  # the task's goal holds on this step
    success: bool = False  # the episode has succeeded (goal held long enough)
    pso_active: bool = False
    palm: np.ndarray | None = None  # (3,) palm (grasp site) position
    ghost: np.ndarray | None = None  # (21, 3) world keypoints of the tracked human hand
    ghost_low_confidence: bool = False  # drawn grey: the tracker's landmarks are unsure


class StudioScene:
    """One scope's (one client's) drawing of a task: body meshes plus overlays.

    `build()` adds the nodes; `update(data, overlay)` moves every dynamic body and the
    overlays in one atomic batch. Node names: `/studio/bodies/<body name>`, `/studio/target`,
    `/studio/ghost/points`, `/studio/ghost/bones`, `/studio/pso_zone`, `/studio/success`,
    `/studio/reward_field`.
    """

    def __init__(self, host: SceneHost, task_name: str, *, root: str = ROOT) -> None:
        self.host = host
        self.task_name = task_name
        self.root = root
        self.meshes = task_body_meshes(task_name)
        self.body_nodes: dict[int, Any] = {}
        self._dynamic: list[int] = []
        self._writers: list[PoseWriter] = []
        self._last_poses: np.ndarray | None = None
        self._overlay_nodes: dict[str, Any] = {}
        self._ghost_visible = False
        self._ghost_low_confidence = False
        self._reward_field: Any = None

    # ------------------------------------------------------------ build
    def build(self, data: mujoco.MjData | None = None) -> None:
        """Add all nodes (meshes are sent once; later frames only move them)."""
        scene = self.host.scene
        with self.host.atomic():
            for mesh in self.meshes:
                kwargs: dict[str, Any] = {}
                if data is not None:
                    kwargs = {"position": data.xpos[mesh.body_id].copy(),
                              "wxyz": data.xquat[mesh.body_id].copy()}
                node = scene.add_mesh_simple(
                    f"{self.root}/bodies/{mesh.name}", mesh.vertices, mesh.faces,
                    color=mesh.color, opacity=mesh.opacity, flat_shading=False,
                    cast_shadow=False, receive_shadow=False,
                    side="double" if mesh.body_id == 0 else "front", **kwargs)
                self.body_nodes[mesh.body_id] = node
                if not mesh.static:
                    self._dynamic.append(mesh.body_id)
                    self._writers.append(pose_writer(node))
            self._overlay_nodes["target"] = scene.add_icosphere(
                f"{self.root}/target", radius=0.035, color=TARGET_COLOR, opacity=0.35,
                visible=False, cast_shadow=False, receive_shadow=False)
            self._overlay_nodes["pso_zone"] = scene.add_icosphere(
                f"{self.root}/pso_zone", radius=PSO_ZONE_RADIUS, color=PSO_COLOR, opacity=0.18,
                visible=False, cast_shadow=False, receive_shadow=False)
            self._overlay_nodes["ghost_points"] = scene.add_point_cloud(
                f"{self.root}/ghost/points", points=np.zeros((21, 3), dtype=np.float32),
                colors=GHOST_COLOR, point_size=0.008, point_shape="circle",
                precision="float32", visible=False)
            self._overlay_nodes["ghost_bones"] = scene.add_line_segments(
                f"{self.root}/ghost/bones", points=np.zeros((len(HAND_BONES), 2, 3), np.float32),
                colors=GHOST_COLOR, thickness=0.003, thickness_units="world", visible=False)
            self._overlay_nodes["success"] = scene.add_label(
                f"{self.root}/success", text="SUCCESS", visible=False)

    # ------------------------------------------------------------ per frame
    def update(self, data: mujoco.MjData, overlay: Overlay | None = None) -> int:
        """Move every dynamic body (and the overlays) in one atomic batch.

        Returns the number of bodies whose pose changed (unchanged poses are not resent).
        """
        bodies = self._dynamic
        poses = np.concatenate([data.xpos[bodies], data.xquat[bodies]], axis=1)
        if self._last_poses is None or len(self._last_poses) != len(poses):
            changed = np.arange(len(bodies))
        else:  # one vectorised comparison instead of one per body
            changed = np.flatnonzero(np.any(np.abs(poses - self._last_poses) > 1e-7, axis=1))
        self._last_poses = poses
        with self.host.atomic():
            for i in changed:
                self._writers[i](poses[i, :3], poses[i, 3:])
            if overlay is not None:
                self._update_overlay(overlay)
        return len(changed)

    def _update_overlay(self, overlay: Overlay) -> None:
        nodes = self._overlay_nodes
        target = nodes["target"]
        if overlay.target is not None:
            target.position = np.asarray(overlay.target, dtype=np.float64)
            target.visible = True
            color = TARGET_DONE_COLOR if overlay.goal else TARGET_COLOR
            if tuple(target.color) != color:
                target.color = color
        else:
            target.visible = False
        zone = nodes["pso_zone"]
        if overlay.palm is not None and overlay.pso_active:
            zone.position = np.asarray(overlay.palm, dtype=np.float64)
            zone.visible = True
        else:
            zone.visible = False
        success = nodes["success"]
        if overlay.success and overlay.target is not None:
            success.position = np.asarray(overlay.target, dtype=np.float64) + np.array([0.0, 0.0, 0.08])
        success.visible = bool(overlay.success)
        self._set_ghost(overlay.ghost, overlay.ghost_low_confidence)

    def _set_ghost(self, keypoints: np.ndarray | None, low_confidence: bool = False) -> None:
        points, bones = self._overlay_nodes["ghost_points"], self._overlay_nodes["ghost_bones"]
        if keypoints is None or not np.all(np.isfinite(keypoints)):
            if self._ghost_visible:
                points.visible = bones.visible = False
                self._ghost_visible = False
            return
        kp = np.asarray(keypoints, dtype=np.float32)
        points.points = kp
        bones.points = kp[np.asarray(HAND_BONES)]
        if low_confidence != self._ghost_low_confidence:
            color = GHOST_LOW_CONFIDENCE_COLOR if low_confidence else GHOST_COLOR
            points.colors = bones.colors = color
            self._ghost_low_confidence = low_confidence
        if not self._ghost_visible:
            points.visible = bones.visible = True
            self._ghost_visible = True

    # ------------------------------------------------------------ reward field
    def set_reward_field(self, points: np.ndarray | None, values: np.ndarray | None = None,
                         *, point_size: float = 0.012) -> None:
        """Show a learned reward as coloured points (N, 3) with values (N,); None hides it."""
        if self._reward_field is not None:
            self._reward_field.remove()
            self._reward_field = None
        if points is None or values is None:
            return
        pts = np.asarray(points, dtype=np.float32)
        self._reward_field = self.host.scene.add_point_cloud(
            f"{self.root}/reward_field", points=pts, colors=colormap(values),
            point_size=point_size, point_shape="circle", precision="float32")

    def remove(self) -> None:
        """Remove every node of this scene (e.g. before switching task)."""
        with self.host.atomic():
            for node in [*self.body_nodes.values(), *self._overlay_nodes.values()]:
                node.remove()
            if self._reward_field is not None:
                self._reward_field.remove()
        self.body_nodes.clear()
        self._overlay_nodes.clear()
        self._dynamic.clear()
        self._writers.clear()
        self._last_poses = None
        self._reward_field = None
        self._ghost_visible = False


def node_names(meshes: Sequence[BodyMesh], root: str = ROOT) -> list[str]:
    """Scene-tree names of the body nodes (what a browser test waits for)."""
    return [f"{root}/bodies/{m.name}" for m in meshes]

