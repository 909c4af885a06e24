"""Base alignment maths: Umeyama, Euler/rotation helpers, base kinematics, workspace mapping."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from backend.retarget.alignment import (
    AlignmentError,
    BaseKinematics,
    WorkspaceMapping,
    align_base,
    euler_xyz,
    rot_xyz,
    rotation_exp,
    rotation_log,
    umeyama,
)
from backend.sim.tasks import load


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


@pytest.mark.parametrize("seed", range(5))
def test_umeyama_recovers_a_known_similarity_transform(seed):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(7, 3))
    rot, scale, trans = _random_rotation(rng), rng.uniform(0.5, 2.0), rng.normal(size=3)
    dst = scale * src @ rot.T + trans
    s, r, t = umeyama(src, dst)
    assert s == pytest.approx(scale, rel=1e-10)
    np.testing.assert_allclose(r, rot, atol=1e-10)
    np.testing.assert_allclose(t, trans, atol=1e-10)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_umeyama_rigid_and_noisy():
    rng = np.random.default_rng(7)
    src = rng.normal(size=(20, 3))
    rot, trans = _random_rotation(rng), rng.normal(size=3)
    dst = src @ rot.T + trans + rng.normal(0, 1e-3, (20, 3))
    s, r, t = umeyama(src, dst, with_scale=False)
    assert s == 1.0
    assert np.abs(r - rot).max() < 5e-3
    assert np.abs(t - trans).max() < 5e-3


def test_umeyama_never_returns_a_reflection():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(6, 3))
    mirrored = src * np.array([-1.0, 1.0, 1.0])
    _, r, _ = umeyama(src, mirrored)
    assert np.linalg.det(r) == pytest.approx(1.0)


@pytest.mark.parametrize("points", [np.zeros((2, 3)), np.zeros((5, 3)),
                                    np.outer(np.arange(5.0), [1.0, 2.0, 3.0])])
def test_umeyama_rejects_degenerate_point_sets(points):
    with pytest.raises(AlignmentError):
        umeyama(points, points)


def test_rotation_helpers_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(20):
        angles = rng.uniform(-1.2, 1.2, 3)
        np.testing.assert_allclose(euler_xyz(rot_xyz(angles)), angles, atol=1e-12)
        vec = rng.normal(size=3)
        vec *= rng.uniform(0.0, 3.0) / np.linalg.norm(vec)
        np.testing.assert_allclose(rotation_log(rotation_exp(vec)), vec, atol=1e-9)


def test_base_kinematics_matches_mujoco_and_inverts():
    task = load("relocate")
    model = task.model
    data = mujoco.MjData(model)
    base = BaseKinematics(model)
    forearm = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "forearm")
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(base.lower, base.upper)
        data.qpos[:] = 0.0
        data.qpos[base.qpos_index] = q
        mujoco.mj_kinematics(model, data)
        rot, pos = base.forward(q)
        np.testing.assert_allclose(rot, data.xmat[forearm].reshape(3, 3), atol=1e-12)
        np.testing.assert_allclose(pos, data.xpos[forearm], atol=1e-12)
        np.testing.assert_allclose(base.inverse(rot, pos), q, atol=1e-12)


def test_align_base_recovers_base_joints_and_clamps():
    task = load("relocate")
    base = BaseKinematics(task.model)
    from backend.retarget.ik import HandKinematics

    palm = HandKinematics(task).palm_points
    q = np.array([0.1, 0.05, 0.2, 0.3, -0.1, 0.05])
    fit = align_base(base.transform_points(q, palm), palm, base)
    np.testing.assert_allclose(fit.base.q, q, atol=1e-10)
    assert not fit.base.clamped
    far = base.transform_points(np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0]), palm)
    fit = align_base(far, palm, base)
    assert fit.base.clamped and fit.base.q[2] == pytest.approx(base.upper[2])


def test_workspace_mapping_round_trip_and_gain():
    rng = np.random.default_rng(2)
    keypoints = rng.normal(0, 0.05, (21, 3)) + np.array([0.1, -0.05, 0.6])
    mapping = WorkspaceMapping(gain=1.5)
    world = mapping.to_world(keypoints)
    np.testing.assert_allclose(mapping.to_tracker(world), keypoints, atol=1e-12)
    # The hand's shape is only rotated; its position moves by gain × the tracker offset.
    np.testing.assert_allclose(np.linalg.norm(world[5] - world[0]),
                               np.linalg.norm(keypoints[5] - keypoints[0]))
    offset = mapping.rotation @ (keypoints[0] - mapping.tracker_origin)
    np.testing.assert_allclose(world[0], mapping.world_origin + 1.5 * offset)
    assert WorkspaceMapping.from_dict(mapping.to_dict()).gain == 1.5
    with pytest.raises(ValueError):
        WorkspaceMapping(rotation=np.diag([1.0, 1.0, -1.0]))
