"""The learners' maths against references: CG vs numpy.linalg.solve, hand-computed GAE, the
DAPG weight schedule, AIRL logits, the reward normaliser's EMA, Fisher-vector products vs
autodiff of the KL, z-rotation augmentation vs a physically rotated scene, state masking."""

from __future__ import annotations

import itertools

import mujoco
import numpy as np
import pytest
import torch

from backend.learn.maths import (
    RewardNormaliser,
    airl_f,
    airl_logits,
    cg_solve,
    dapg_demo_weight,
    discounted_returns,
    gae,
    mask_state,
    npg_step_size,
    rotate_z,
    rotation_frame,
)
from backend.learn.networks import GaussianMLPPolicy
from backend.learn.npg import fisher_vector_product, fisher_vector_product_autodiff
from backend.sim import tasks
from backend.sim.env import Simulation


# ----------------------------------------------------------------------------- CG / NPG
def test_cg_matches_numpy_solve() -> None:
    rng = np.random.default_rng(0)
    m = rng.normal(size=(20, 20))
    a = m @ m.T + 0.5 * np.eye(20)
    b = rng.normal(size=20)
    x = cg_solve(lambda v: a @ v, b, iters=60, residual_tol=1e-20)
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-8, atol=1e-10)
    # torch tensors and a warm start work the same way
    xt = cg_solve(lambda v: torch.as_tensor(a) @ v, torch.as_tensor(b), iters=60,
                  x0=torch.as_tensor(b), residual_tol=1e-20)
    np.testing.assert_allclose(xt.numpy(), np.linalg.solve(a, b), rtol=1e-8, atol=1e-10)


def test_npg_step_size_matches_kl_budget() -> None:
    g = np.array([1.0, 2.0, -1.0])
    f = np.diag([2.0, 1.0, 4.0])
    d = np.linalg.solve(f, g)
    alpha = npg_step_size(g, d, 0.05)
    step = alpha * d
    assert step @ f @ step == pytest.approx(0.05)  # ½ stepᵀF step = δ/2


def test_fisher_vector_product_matches_kl_hessian() -> None:
    rng = np.random.default_rng(1)
    policy = GaussianMLPPolicy(6, 3, (5, 4), seed=0)
    policy.set_normalisation(rng.normal(size=6), rng.uniform(0.5, 2, 6), rng.normal(size=3),
                             rng.uniform(0.5, 2, 3))
    with torch.no_grad():
        policy.log_std.copy_(torch.as_tensor(rng.normal(size=3) * 0.3))
        policy.layers[-1].weight.mul_(30)
    obs = torch.as_tensor(rng.normal(size=(40, 6)))
    v = torch.as_tensor(rng.normal(size=policy.flat_parameters().numel()))
    fast = fisher_vector_product(policy, obs, 1e-3)(v)
    auto = fisher_vector_product_autodiff(policy, obs, 1e-3)(v)
    # reference: Hessian of the mean KL(old ‖ θ) at θ = old, by double backprop
    with torch.no_grad():
        mean_old, log_std_old = policy(obs), policy.log_std.detach().clone()
    kl = GaussianMLPPolicy.kl(mean_old, log_std_old, policy(obs), policy.log_std).mean()
    grad = torch.cat([g.reshape(-1) for g in torch.autograd.grad(
        kl, [*policy.mean_parameters(), policy.log_std], create_graph=True)])
    hvp = torch.cat([g.reshape(-1) for g in torch.autograd.grad(
        (grad * v).sum(), [*policy.mean_parameters(), policy.log_std])]) + 1e-3 * v
    torch.testing.assert_close(fast, auto, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(fast, hvp, rtol=1e-8, atol=1e-10)


# ----------------------------------------------------------------------------- GAE
def test_gae_hand_computed() -> None:
    rewards = np.array([1.0, 2.0, 3.0])
    values = np.array([0.5, 1.0, 1.5])
    # δ = [1.4, 2.35, 3.3]; γλ = 0.72
    adv = gae(rewards, values, 2.0, gamma=0.9, lam=0.8)
    np.testing.assert_allclose(adv, [4.80272, 4.726, 3.3])
    np.testing.assert_allclose(discounted_returns(rewards, 0.9), [5.23, 4.7, 3.0])
    # batched (N, T) form equals row by row; λ = 1 with V = 0 gives the returns
    batch = gae(np.stack([rewards, rewards[::-1]]), np.stack([values, values]), [2.0, 0.0],
                0.9, 0.8)
    np.testing.assert_allclose(batch[0], adv)
    np.testing.assert_allclose(batch[1], gae(rewards[::-1], values, 0.0, 0.9, 0.8))
    np.testing.assert_allclose(gae(rewards, np.zeros(3), 0.0, 0.9, 1.0),
                               discounted_returns(rewards, 0.9))


def test_gae_rejects_mismatched_shapes() -> None:
    with pytest.raises(ValueError, match="do not match"):
        gae(np.zeros((2, 3)), np.zeros((2, 4)), np.zeros(2), 0.9, 0.9)


# ----------------------------------------------------------------------------- DAPG
def test_dapg_demo_weight_schedule() -> None:
    assert dapg_demo_weight(0, 0.1, 0.95, "constant") == pytest.approx(0.1)
    assert dapg_demo_weight(3, 0.1, 0.95, "constant") == pytest.approx(0.1 * 0.95 ** 3)
    adv = np.array([-1.0, 0.5, 2.5])
    assert dapg_demo_weight(2, 0.1, 0.95, "max_advantage", adv) == pytest.approx(
        0.1 * 0.95 ** 2 * 2.5)
    weights = [dapg_demo_weight(k, 0.1, 0.95, "constant") for k in range(50)]
    assert all(a > b for a, b in itertools.pairwise(weights))
    with pytest.raises(ValueError, match="advantages"):
        dapg_demo_weight(0, 0.1, 0.95, "max_advantage")
    with pytest.raises(ValueError, match="form"):
        dapg_demo_weight(0, 0.1, 0.95, "paper")


# ----------------------------------------------------------------------------- AIRL
def test_airl_logits_give_the_airl_discriminator() -> None:
    rng = np.random.default_rng(2)
    g, h, h2, log_pi = (rng.normal(size=50) for _ in range(4))
    gamma = 0.99
    f = airl_f(g, h, h2, gamma)
    np.testing.assert_allclose(f, g + gamma * h2 - h)
    d = 1.0 / (1.0 + np.exp(-airl_logits(g, h, h2, log_pi, gamma)))
    np.testing.assert_allclose(d, np.exp(f) / (np.exp(f) + np.exp(log_pi)), rtol=1e-12)


def test_reward_normaliser_ema() -> None:
    norm = RewardNormaliser(0.1)
    assert (norm.mu, norm.sigma) == (0.0, 1.0)  # μ0 = 0, σ0 = 1
    b1, b2 = np.array([1.0, 3.0]), np.array([10.0, 14.0, 12.0])
    norm.update(b1)
    mu1, sigma1 = 0.1 * 2.0, 0.9 * 1.0 + 0.1 * 1.0
    assert (norm.mu, norm.sigma) == pytest.approx((mu1, sigma1))
    norm.update(b2)
    mu2 = 0.9 * mu1 + 0.1 * 12.0
    sigma2 = 0.9 * sigma1 + 0.1 * np.std(b2)
    assert (norm.mu, norm.sigma) == pytest.approx((mu2, sigma2))
    np.testing.assert_allclose(norm.normalise(b2), (b2 - mu2) / sigma2)
    restored = RewardNormaliser(0.5)
    restored.load_state_dict(norm.state_dict())
    assert restored.state_dict() == norm.state_dict()
    off = RewardNormaliser(0.0)
    off.update(b2)
    np.testing.assert_array_equal(off.normalise(b2), b2)


def test_mask_state() -> None:
    obs = np.arange(2 * 39, dtype=float).reshape(2, 39)
    masked = mask_state(obs, 30)
    assert masked.shape == (2, 9)
    np.testing.assert_array_equal(masked, obs[:, 30:])
    np.testing.assert_array_equal(mask_state(obs, 0), obs)
    with pytest.raises(ValueError):
        mask_state(obs, 39)


def test_masked_discriminator_ignores_hand_dimensions() -> None:
    from backend.learn.airl import AIRLDiscriminator

    disc = AIRLDiscriminator(39, (16, 16), mask_start=30, seed=0)
    obs = torch.randn(5, 39, dtype=torch.float64)
    moved = obs.clone()
    moved[:, :30] += 3.0
    torch.testing.assert_close(disc.g_value(obs), disc.g_value(moved))
    changed = obs.clone()
    changed[:, 36] += 1.0
    assert not torch.allclose(disc.g_value(obs), disc.g_value(changed))


def test_discriminator_input_normalisation_standardises_expert_inputs() -> None:
    from backend.learn.airl import AIRLDiscriminator

    rng = np.random.default_rng(0)
    expert = rng.normal(0.0, 1.0, (500, 39)) * np.r_[np.ones(30), np.linspace(0.01, 0.08, 9)]
    expert[:, 38] = 0.25  # a constant dimension keeps scale 1
    disc = AIRLDiscriminator(39, (16, 16), mask_start=30, seed=0)
    plain = disc.g_value(torch.as_tensor(expert))
    disc.set_input_normalisation(expert)
    inputs = disc._inputs(torch.as_tensor(expert)).numpy()
    np.testing.assert_allclose(inputs[:, :8].mean(0), 0.0, atol=1e-12)
    np.testing.assert_allclose(inputs[:, :8].std(0), 1.0, rtol=1e-12)
    np.testing.assert_array_equal(inputs[:, 8], 0.0)
    assert float(disc.in_scale[8]) == 1.0
    assert not torch.allclose(disc.g_value(torch.as_tensor(expert)), plain)

    # Saved and restored with the networks; a state saved without the buffers loads as identity.
    copy = AIRLDiscriminator(39, (16, 16), mask_start=30, seed=1)
    copy.load_state_dict(disc.state_dict())
    torch.testing.assert_close(copy.g_value(torch.as_tensor(expert)),
                               disc.g_value(torch.as_tensor(expert)))
    old = {k: v for k, v in AIRLDiscriminator(39, (16, 16), mask_start=30, seed=0).state_dict().items()
           if not k.startswith("in_")}
    copy.load_state_dict(old)
    torch.testing.assert_close(copy.g_value(torch.as_tensor(expert)), plain)


# ----------------------------------------------------------------------------- augmentation
def _relocate_scene(task):
    rng = np.random.default_rng(3)
    state = task.sample_initial_state(rng)
    qpos = state["qpos"].copy()
    model = task.model
    for j in range(6, 30):  # finger joints somewhere inside their ranges
        lo, hi = model.jnt_range[j]
        qpos[j] = rng.uniform(lo, hi) if hi > lo else 0.0
    qpos[:6] = [0.05, 0.03, 0.08, 0.0, 0.3, 0.2]  # ARTx ARTy ARTz ARRx(=0) ARRy(yaw) ARRz
    state["qpos"] = qpos
    return state


def test_rotate_z_matches_a_physically_rotated_relocate_scene() -> None:
    task = tasks.load("relocate")
    frame = rotation_frame(task)
    state = _relocate_scene(task)
    obs = Simulation(task).reset(state)
    theta = np.radians(20.0)
    rot_obs, _ = rotate_z(frame, obs[None], None, np.array([theta]))
    rot_obs = rot_obs[0]
    # the rotation centre: the base joints' anchor (the vertical yaw axis) at zero slides
    data = mujoco.MjData(task.model)
    mujoco.mj_forward(task.model, data)
    centre = data.xanchor[mujoco.mj_name2id(task.model, mujoco.mjtObj.mjOBJ_JOINT, "ARRy")]
    c, s = np.cos(theta), np.sin(theta)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    rotated = {k: v.copy() for k, v in state.items()}
    rotated["obj_pos"] = centre + rz @ (state["obj_pos"] - centre)
    rotated["target_pos"] = centre + rz @ (state["target_pos"] - centre)
    rotated["qpos"][:30] = rot_obs[:30]
    physical = Simulation(task).reset(rotated)
    # relative vectors (palm−obj, palm−tgt, obj−tgt) agree with the rotated observation
    np.testing.assert_allclose(physical[30:], rot_obs[30:], atol=5e-3)
    np.testing.assert_allclose(rot_obs[30:33], rz @ obs[30:33], atol=1e-12)
    # the scene really changed, and finger joints and the non-horizontal base joints did not
    assert np.abs(rot_obs[30:] - obs[30:]).max() > 0.01
    np.testing.assert_array_equal(rot_obs[6:30], obs[6:30])
    np.testing.assert_array_equal(rot_obs[[1, 3, 5]], obs[[1, 3, 5]])
    assert rot_obs[4] == pytest.approx(obs[4] + theta)


def test_rotate_z_moves_actions_with_the_state() -> None:
    task = tasks.load("relocate")
    frame = rotation_frame(task)
    state = _relocate_scene(task)
    obs = Simulation(task).reset(state)
    # an action that commands exactly the current base pose
    action = np.zeros(task.act_dim)
    action[:6] = task.unscale_ctrl(np.r_[obs[:6], task.act_mean[6:]])[:6]
    action[6:] = np.linspace(-0.5, 0.5, task.act_dim - 6)
    angles = np.array([0.3])
    rot_obs, rot_act = rotate_z(frame, obs[None], action[None], angles)
    ctrl = task.act_mean + rot_act[0] * task.act_rng
    np.testing.assert_allclose(ctrl[:6], rot_obs[0, :6], atol=1e-12)
    np.testing.assert_array_equal(rot_act[0, 6:], action[6:])
    # rotating back undoes it
    back_obs, back_act = rotate_z(frame, rot_obs, rot_act, -angles)
    np.testing.assert_allclose(back_obs[0], obs, atol=1e-9)
    np.testing.assert_allclose(back_act[0], action, atol=1e-9)


def test_rotate_z_door_vectors_and_tasks_without_symmetry() -> None:
    door = tasks.load("door")
    frame = rotation_frame(door)
    obs = np.random.default_rng(4).normal(size=(3, 39))
    out, _ = rotate_z(frame, obs, None, np.array([0.1, 0.2, 0.3]))
    keep = [i for i in range(39) if not any(s <= i < s + 3 for s in (29, 32, 35))]
    np.testing.assert_array_equal(out[:, keep], obs[:, keep])
    np.testing.assert_allclose(np.linalg.norm(out[:, 35:38], axis=1),
                               np.linalg.norm(obs[:, 35:38], axis=1))
    with pytest.raises(ValueError, match="no z-rotation"):
        rotation_frame(tasks.load("hammer"))
