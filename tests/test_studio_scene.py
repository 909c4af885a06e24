"""Studio scene: one merged mesh node per body, collision geoms hidden, atomic pose updates."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from backend.retarget import keypoints as K
from backend.sim import constants as C
from backend.sim import tasks
from backend.sim.env import Simulation
from backend.studio import scene as S


@pytest.mark.parametrize("task_name", tasks.task_names())
def test_one_mesh_per_body_without_collision_geoms(task_name):
    model = tasks.load(task_name).model
    meshes = S.body_meshes(model)
    ids = [m.body_id for m in meshes]
    assert len(ids) == len(set(ids)), "a body appears twice"
    visual = S.visual_geoms(model)
    assert visual and all(model.geom_group[g] in S.VISUAL_GEOM_GROUPS for g in visual)
    assert not any(model.geom_group[g] == C.COLLISION_GEOM_GROUP for g in visual)
    # Exactly the bodies that own a drawable visual geom get a node.
    assert set(ids) == {int(model.geom_bodyid[g]) for g in visual}
    for mesh in meshes:
        expected = sum(len(S.geom_mesh(model, g).vertices)
                       for g in visual if model.geom_bodyid[g] == mesh.body_id)
        assert mesh.vertices.shape == (expected, 3), mesh.name  # no collision vertices merged in
        assert mesh.faces.max() < len(mesh.vertices)


def test_relocate_bodies_and_static_flags():
    model = tasks.load("relocate").model
    meshes = {m.name: m for m in S.body_meshes(model)}
    assert {"palm", "forearm", "ffdistal", "thdistal", "Object", "table", "world"} <= set(meshes)
    assert "vive_tracker" not in meshes  # its only geom is a group-3 marker
    assert meshes["table"].static and meshes["world"].static
    assert not meshes["palm"].static and not meshes["Object"].static


def test_primitives_have_mujoco_dimensions():
    capsule = S._primitive(mujoco.mjtGeom.mjGEOM_CAPSULE, np.array([0.01, 0.03, 0.0]))
    assert np.allclose(capsule.bounds[1] - capsule.bounds[0], [0.02, 0.02, 0.08], atol=1e-3)
    box = S._primitive(mujoco.mjtGeom.mjGEOM_BOX, np.array([0.1, 0.2, 0.3]))
    assert np.allclose(box.extents, [0.2, 0.4, 0.6])
    ellipsoid = S._primitive(mujoco.mjtGeom.mjGEOM_ELLIPSOID, np.array([0.1, 0.2, 0.3]))
    assert np.allclose(ellipsoid.extents, [0.2, 0.4, 0.6], atol=1e-6)


def test_hand_bones_match_the_keypoint_model():
    assert {tuple(sorted(b)) for b in S.HAND_BONES} == {tuple(sorted(b)) for b in K.BONES}


def test_colormap():
    rgb = S.colormap(np.array([0.0, 0.5, 1.0, np.nan]))
    assert rgb.shape == (4, 3) and rgb.dtype == np.uint8
    assert tuple(rgb[0]) == (68, 1, 84) and tuple(rgb[2]) == (253, 231, 37)


@pytest.fixture(scope="module")
def viser_server():
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()


def test_scene_nodes_and_atomic_update(viser_server):
    sim = Simulation(tasks.load("relocate"))
    scene = S.StudioScene(viser_server, "relocate")
    scene.build(sim.data)
    try:
        for name in S.node_names(scene.meshes):
            assert viser_server.scene.get_handle_by_name(name) is not None, name
        assert len(scene.body_nodes) == len(scene.meshes) == 28
        # The pinned viser's internals are what the fast pose path expects; if an upgrade
        # moves them, the public setters take over and this flags it.
        assert all(writer.fast for writer in scene._writers)
        sim.apply(np.full(sim.model.nu, 0.3))
        overlay = S.Overlay(target=np.array([0.1, 0.1, 0.2]), goal=True, pso_active=True,
                            palm=sim.task.palm_position(sim.data),
                            ghost=np.random.default_rng(0).random((21, 3)))
        moved = scene.update(sim.data, overlay)
        dynamic = [m for m in scene.meshes if not m.static]
        assert moved == len(dynamic)
        for mesh in dynamic:
            node = scene.body_nodes[mesh.body_id]
            assert np.allclose(node.position, sim.data.xpos[mesh.body_id])
            assert np.allclose(node.wxyz, sim.data.xquat[mesh.body_id])
        assert scene.update(sim.data, overlay) == 0  # unchanged poses are not resent
        assert scene._overlay_nodes["pso_zone"].visible
        assert scene._overlay_nodes["ghost_points"].visible
        assert tuple(scene._overlay_nodes["target"].color) == S.TARGET_DONE_COLOR
        scene.set_reward_field(np.zeros((5, 3)), np.arange(5.0))
        assert viser_server.scene.get_handle_by_name("/studio/reward_field") is not None
    finally:
        scene.remove()
    assert viser_server.scene.get_handle_by_name("/studio/bodies/palm") is None
