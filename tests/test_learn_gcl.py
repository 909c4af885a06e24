"""Guided cost learning: the objective against its closed form, the regularisers on known
sequences, the cost learning to prefer demo states, reward maps and the fixed-reward
evaluation of a GCL run."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from backend.learn.base import EpisodeBatch
from backend.learn.configs import make_config
from backend.learn.fixed_reward import FrozenReward
from backend.learn.gcl import GCLCost, gcl_loss, lcr_penalty, mono_penalty
from backend.learn.networks import GaussianMLPPolicy
from backend.learn.training import run_training, state_reward_from_state
from backend.sim.sampler import SerialSampler
from tests.test_learn_algorithms import tiny_demos, tiny_overrides, tiny_task


def test_the_objective_and_its_gradient_have_the_closed_form():
    demo = torch.tensor([1.0, 3.0], dtype=torch.float64, requires_grad=True)
    sample = torch.tensor([2.0, 0.5, 4.0], dtype=torch.float64, requires_grad=True)
    log_q = torch.tensor([-10.0, -12.0, -9.0], dtype=torch.float64)
    loss = gcl_loss(demo, sample, log_q)
    z = np.exp(-log_q.numpy())
    expected = 2.0 + math.log(np.mean(z * np.exp(-sample.detach().numpy())))
    assert float(loss) == pytest.approx(expected)
    loss.backward()
    # ∂L/∂c_demo = 1/N; ∂L/∂c_j = −w_j, w the importance weights z_j e^{−c_j} normalised.
    w = z * np.exp(-sample.detach().numpy())
    np.testing.assert_allclose(demo.grad.numpy(), [0.5, 0.5])
    np.testing.assert_allclose(sample.grad.numpy(), -w / w.sum())
    # Stable where the plain formula overflows: 200-step trajectories give log q of -5000.
    big = gcl_loss(demo.detach(), sample.detach(), log_q * 500)
    assert math.isfinite(float(big))


def test_the_regularisers_on_known_sequences():
    linear = torch.tensor([[5.0, 4.0, 3.0, 2.0]], dtype=torch.float64)
    assert float(lcr_penalty(linear)) == 0.0  # a constant rate: no second differences
    bent = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64)
    assert float(lcr_penalty(bent)) == pytest.approx(4.0)  # (0 - 2 + 0)^2
    assert float(mono_penalty(linear)) == 0.0  # falls by 1 a step: no rise beyond the margin
    rising = torch.tensor([[0.0, 3.0, 3.0]], dtype=torch.float64)
    assert float(mono_penalty(rising)) == pytest.approx(4.0)  # max(0, 3 - 0 - 1)^2


def test_the_cost_learns_to_be_lower_on_demo_states():
    task = tiny_task("relocate")
    demos = list(tiny_demos("relocate"))
    cfg = make_config("gcl", tiny_overrides("gcl", cost_steps=60, cost_warmup_steps=0,
                                            state_masking=True))
    cost = GCLCost(cfg, task, demos)
    policy = GaussianMLPPolicy(task.obs_dim, task.act_dim, seed=0)
    samples = SerialSampler(task).sample(policy.snapshot(), 4, seed=21)
    shifted = EpisodeBatch.from_trajectories(samples)
    shifted.next_observations[..., 30:] += 0.3  # policy states away from the demos'
    first = cost.update(shifted, policy, 1)
    later = cost.update(shifted, policy, 2)
    assert later["cost_demo_mean"] < later["cost_sample_mean"]
    assert later["disc_loss"] < first["disc_loss"]


def test_a_gcl_run_leaves_a_reward_to_map_and_to_train_a_fresh_policy_on():
    task = tiny_task("relocate")
    cfg = make_config("gcl", tiny_overrides("gcl", state_masking=True))
    result = run_training("gcl", cfg, task, list(tiny_demos("relocate")), SerialSampler(task))
    fn = state_reward_from_state(result.state, task)
    obs = np.zeros((3, task.obs_dim))
    np.testing.assert_allclose(fn(obs), result.reward_model.state_reward(obs))
    frozen = FrozenReward.from_state(result.state)
    assert "GCL's −c(s′)" in frozen.describe() and "masked" in frozen.describe()
    again = FrozenReward.from_bytes(frozen.to_bytes())
    npg = make_config("npg", tiny_overrides("npg"))
    seen = []
    run_training("npg", npg, task, [], SerialSampler(task), frozen_reward=again,
                 progress=seen.append)
    assert len(seen) == 2 and all(m["learned_reward_mean"] is not None for m in seen)
