"""AIRL's diagnostics and the switches added for learning from recordings: per-class
discriminator metrics, the state-only discriminator, the gradient penalty (against finite
differences), the progress ranking (it orders a demo's states), the learned-vs-true reward
correlation, and the reward along the demos."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from backend.core.trajectory import Trajectory
from backend.learn.airl import AdversarialReward, AIRLReward, ranked_demos
from backend.learn.base import EpisodeBatch, correlation
from backend.learn.configs import make_config
from backend.learn.networks import GaussianMLPPolicy
from backend.learn.reward_maps import reward_along_demos
from tests.test_learn_algorithms import tiny_demos, tiny_overrides, tiny_task


def test_class_metrics_split_accuracy_and_mean_d_by_label():
    logits = torch.tensor([3.0, -1.0, -2.0, 0.5], dtype=torch.float64)
    labels = torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=torch.float64)
    log_pi = torch.tensor([-1.0, -3.0, -9.0, -11.0], dtype=torch.float64)
    out = AdversarialReward.class_metrics(logits, labels, log_pi)
    d = torch.sigmoid(logits).numpy()
    assert out["disc_expert_accuracy"] == 0.5 and out["disc_policy_accuracy"] == 0.5
    assert out["disc_expert_d"] == pytest.approx(d[:2].mean())
    assert out["disc_policy_d"] == pytest.approx(d[2:].mean())
    assert (out["expert_log_pi"], out["policy_log_pi"]) == (-2.0, -10.0)


def test_correlation_of_learned_and_true_reward():
    a = np.array([[1.0, 2.0], [3.0, 4.0]])
    assert correlation(a, 2 * a + 1) == pytest.approx(1.0)
    assert correlation(a, -a) == pytest.approx(-1.0)
    assert correlation(a, np.ones_like(a)) is None  # no NaN in a metric record


def _reward(**overrides) -> tuple[AIRLReward, GaussianMLPPolicy, EpisodeBatch]:
    task = tiny_task("relocate")
    demos = list(tiny_demos("relocate"))
    cfg = make_config("airl", tiny_overrides("airl", state_masking=True, **overrides))
    policy = GaussianMLPPolicy(task.obs_dim, task.act_dim, seed=0)
    return AIRLReward(cfg, task, demos), policy, EpisodeBatch.from_trajectories(demos)


def test_the_state_only_discriminator_leaves_log_pi_out_of_the_logit():
    reward, _, _ = _reward(disc_policy_term="none")
    obs = torch.as_tensor(reward.expert.observations[:5])
    nxt = torch.as_tensor(reward.expert.next_observations[:5])
    act = torch.as_tensor(reward.expert.actions[:5])
    log_pi = torch.full((5,), -7.0, dtype=torch.float64)
    f = reward.discriminator.f_value(obs, nxt, reward.cfg.gamma)
    torch.testing.assert_close(reward._logits(obs, act, nxt, log_pi), f)
    airl, _, _ = _reward()
    f = airl.discriminator.f_value(obs, nxt, airl.cfg.gamma)
    torch.testing.assert_close(airl._logits(obs, act, nxt, log_pi), f + 7.0)


def test_gradient_penalty_equals_finite_differences_in_the_standardised_inputs():
    reward, policy, batch = _reward(disc_grad_penalty=1.0)
    reward._minibatch(batch, policy, keep_inputs=True)
    state = reward.rng.bit_generator.state
    penalty = float(reward._gradient_penalty())
    # The same interpolates again (same rng draw), slopes by central differences in the
    # networks' input space: x_std = (x - shift) / scale, so ∂/∂x_std = scale · ∂/∂x.
    reward.rng.bit_generator.state = state
    obs, act, nxt = reward._inputs
    size = obs.shape[0] // 2
    eps = torch.as_tensor(reward.rng.random((size, 1)))
    mix = [eps * x[:size] + (1 - eps) * x[size:] for x in (obs, act, nxt)]
    scale = reward._state_input_scale()
    zero = torch.zeros(size, dtype=torch.float64)
    squared = torch.zeros(size, dtype=torch.float64)
    with torch.no_grad():
        for which in (0, 2):  # s and s' (the action does not enter AIRL's f)
            for j in torch.nonzero(scale).flatten().tolist():
                h = 1e-6 * float(scale[j])
                up = [m.clone() for m in mix]
                down = [m.clone() for m in mix]
                up[which][:, j] += h
                down[which][:, j] -= h
                slope = (reward._logits(*up, zero) - reward._logits(*down, zero)) / (2 * h)
                squared += (slope * scale[j]) ** 2
    assert penalty > 0
    assert penalty == pytest.approx(float(squared.mean()), rel=1e-4)


def test_gradient_penalty_flattens_the_discriminator_between_the_classes():
    steep, policy, _ = _reward(disc_grad_penalty=0.0, disc_steps=60, disc_min_loss=0.0,
                                   disc_warmup_steps=0)
    smooth, _, _ = _reward(disc_grad_penalty=10.0, disc_steps=60, disc_min_loss=0.0,
                           disc_warmup_steps=0)
    noisy = EpisodeBatch.from_trajectories([
        Trajectory(task=d.task, observations=d.observations + 0.05, actions=d.actions,
                   rewards=d.rewards, final_observation=d.final_observation)
        for d in tiny_demos("relocate")])
    for reward in (steep, smooth):
        reward.update(noisy, policy, 0)
        reward._minibatch(noisy, policy, keep_inputs=True)
    assert float(smooth._gradient_penalty()) < 0.5 * float(steep._gradient_penalty())


def _ordered_demo(task, length: int = 40, success: bool = True) -> Trajectory:
    """A relocate demo whose object–target vector shrinks step by step (progress)."""
    obs = np.zeros((length, task.obs_dim))
    obs[:, -3] = np.linspace(0.3, 0.0, length)  # obj − target x
    obs[:, -6] = np.linspace(0.3, 0.0, length)  # palm − target x
    goal = np.zeros(length, dtype=bool)
    if success:
        goal[-30:] = True
    return Trajectory(task="relocate", observations=obs, actions=np.zeros((length, task.act_dim)),
                      rewards=np.zeros(length), goal_achieved=goal)


def test_progress_ranking_learns_to_order_a_successful_demos_states():
    task = tiny_task("relocate")
    demos = [_ordered_demo(task), _ordered_demo(task, success=False)]
    cfg = make_config("airl", tiny_overrides("airl", state_masking=True, progress_ranking=1.0,
                                             progress_min_gap=5))
    reward = AIRLReward(cfg, task, demos)
    assert len(reward.ranked) == 1  # the failed demo gives no ordering
    optimiser = torch.optim.Adam(reward.discriminator.parameters(), lr=1e-2)
    first = None
    for _ in range(150):
        loss, metrics = reward.extra_loss()
        first = metrics["rank_accuracy"] if first is None else first
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    g = reward.state_reward(demos[0].observations)
    assert metrics["rank_accuracy"] > 0.95 and np.all(np.diff(g[::5]) > 0), (first, g[::5])


def test_progress_ranking_needs_a_successful_demo():
    task = tiny_task("relocate")
    with pytest.raises(ValueError, match="none of the 1 given succeeded"):
        ranked_demos(task, [_ordered_demo(task, success=False)])


def test_reward_along_demos_keeps_successful_and_failed_apart():
    task = tiny_task("relocate")
    demos = [_ordered_demo(task, 40), _ordered_demo(task, 300), _ordered_demo(task, 40, False)]
    body = reward_along_demos(lambda obs: -obs[:, -3], task, demos, max_points=50)
    assert [d["success"] for d in body["demos"]] == [True, True, False]
    long = body["demos"][1]
    assert len(long["steps"]) == 50 and long["steps"][0] == 0 and long["steps"][-1] == 299
    np.testing.assert_allclose(long["reward"], -demos[1].observations[long["steps"], -3])
    groups = body["groups"]
    assert (groups["successful"]["count"], groups["failed"]["count"]) == (2, 1)
    # Both successful demos run from -0.3 to 0 over their episode: their mean does too.
    np.testing.assert_allclose(groups["successful"]["mean"], np.linspace(-0.3, 0.0, 21))
