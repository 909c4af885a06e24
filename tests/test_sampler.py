"""Samplers: same seeds → same trajectories in serial and threaded samplers."""

from __future__ import annotations

import numpy as np
import pytest

from backend.sim.sampler import (
    ENVS_PER_THREAD,
    SerialSampler,
    ThreadedSampler,
    batch_envs,
    episode_streams,
)
from backend.sim.tasks import load


class LinearPolicy:
    """Batch-invariant linear-tanh policy (row-wise reductions, no BLAS)."""

    def __init__(self, obs_dim: int, act_dim: int, seed: int = 0) -> None:
        self.w = np.random.default_rng(seed).normal(0, 0.2, (act_dim, obs_dim))

    def __call__(self, obs, noise):
        mean = np.tanh((obs[:, None, :] * self.w[None]).sum(-1))
        return mean if noise is None else mean + 0.2 * noise


@pytest.mark.parametrize("task_name", ["relocate", "door", "hammer", "pen"])
def test_serial_and_threaded_agree(task_name):
    task = load(task_name, horizon=30)
    policy = LinearPolicy(task.obs_dim, task.act_dim)
    serial = SerialSampler(task).sample(policy, 5, seed=7)
    with ThreadedSampler(task, n_envs=3, n_threads=2) as threaded:  # 2 waves, uneven shares
        batched = threaded.sample(policy, 5, seed=7)
    assert len(serial) == len(batched) == 5
    for a, b in zip(serial, batched, strict=True):
        for key in ("observations", "actions", "rewards", "goal_achieved", "qpos", "qvel",
                    "final_observation"):
            np.testing.assert_array_equal(a.arrays()[key], b.arrays()[key])
        for key, value in a.init_state.items():
            np.testing.assert_array_equal(value, b.init_state[key])


def test_seeds_change_episodes_and_deterministic_mode():
    task = load("relocate", horizon=10)
    policy = LinearPolicy(task.obs_dim, task.act_dim)
    sampler = SerialSampler(task)
    a = sampler.sample(policy, 2, seed=1)
    b = sampler.sample(policy, 2, seed=2)
    assert not np.array_equal(a[0].init_state["obj_pos"], b[0].init_state["obj_pos"])
    assert not np.array_equal(a[0].init_state["obj_pos"], a[1].init_state["obj_pos"])
    det = sampler.sample(policy, 1, seed=1, deterministic=True)[0]
    mean = policy(det.observations, None)
    np.testing.assert_allclose(det.actions, mean)
    # The episode's initial state comes from its own stream: same as a direct draw.
    layout, _ = episode_streams(1, 0)
    np.testing.assert_array_equal(task.sample_initial_state(layout)["target_pos"],
                                  a[0].init_state["target_pos"])


def test_initial_states_and_errors():
    task = load("door", horizon=5)
    policy = LinearPolicy(task.obs_dim, task.act_dim)
    states = [task.sample_initial_state(np.random.default_rng(i)) for i in range(2)]
    with ThreadedSampler(task, n_envs=2) as sampler:
        out = sampler.sample(policy, 2, seed=0, initial_states=states)
        np.testing.assert_array_equal(out[1].init_state["door_body_pos"], states[1]["door_body_pos"])
        with pytest.raises(ValueError, match="initial_states has 2 entries for 3"):
            sampler.sample(policy, 3, seed=0, initial_states=states)

        def broken(obs, noise):
            return np.full((obs.shape[0], task.act_dim + 1), 0.0)

        with pytest.raises(ValueError, match=r"shape \(1, 29\) for 1 observations"):
            sampler.sample(broken, 2, seed=0)
        # The pool still works after a failed call.
        assert len(sampler.sample(policy, 1, seed=0)) == 1


def test_policy_output_shape_is_checked():
    task = load("door", horizon=3)

    def one_row(obs, noise):  # would broadcast to every simulation of the batch
        return np.zeros((1, task.act_dim))

    expected = r"shape \(1, 28\) for 2 observations; expected \(2, 28\)"
    with ThreadedSampler(task, n_envs=2, n_threads=1) as sampler, \
            pytest.raises(ValueError, match=expected):
        sampler.sample(one_row, 2, seed=0)
    with pytest.raises(ValueError, match=r"shape \(28,\)"):
        SerialSampler(task).sample(lambda obs, noise: np.zeros(task.act_dim), 1, seed=0)


def test_default_batch_is_per_thread_and_capped_by_the_work():
    assert batch_envs(2) == 2 * ENVS_PER_THREAD
    assert batch_envs(3, work=5) == 5  # no simulations that a call would never use
    assert batch_envs(2, requested=50, work=200) == 50
    assert batch_envs(2, requested=50, work=7) == 7
    task = load("pen", horizon=3)
    with ThreadedSampler(task, n_threads=2) as sampler:
        assert sampler.n_envs == 2 * ENVS_PER_THREAD
        assert [len(sims) for sims in sampler.sims] == [ENVS_PER_THREAD] * 2


@pytest.mark.server
def test_cli_rejects_a_batch_below_one(tmp_path):
    from tests.helpers.server import dexstudio

    proc = dexstudio("eval", "missing.pt", "--task", "door", "--envs", "0",
                     db=tmp_path / "x.sqlite", check=False)
    assert proc.returncode == 2 and "argument --envs: must be >= 1, got 0" in proc.stderr


def test_every_step_loop_starts_episode_k_of_seed_s_from_the_same_state():
    """One seeding scheme (backend.sim.rollout): the serial and threaded samplers, the
    studio's Reset and its policy watch all start episode k of seed s from one state."""
    from backend.sim.replay import replay
    from backend.sim.rollout import initial_state
    from backend.studio.playback import PolicyWatch
    from backend.studio.session import StudioSession
    from backend.studio.settings import SessionSettings

    task = load("relocate")

    def same(a, b) -> bool:
        return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)

    policy = LinearPolicy(task.obs_dim, task.act_dim)
    serial = SerialSampler(task).sample(policy, 2, seed=11, horizon=3)
    with ThreadedSampler(task, n_envs=2, n_threads=2) as sampler:
        threaded = sampler.sample(policy, 2, seed=11, horizon=3)
    for k in (0, 1):
        assert same(serial[k].init_state, initial_state(task, 11, k))
        assert same(threaded[k].init_state, initial_state(task, 11, k))
        np.testing.assert_array_equal(serial[k].observations, threaded[k].observations)
        # replaying the recorded actions gives the recorded episode back
        np.testing.assert_array_equal(replay(task, serial[k]).observations, serial[k].observations)
    watch = PolicyWatch(task, lambda obs: np.zeros(task.act_dim), run_id=1, which="final",
                        seed=11)
    assert same(watch.episode.init_state, initial_state(task, 11, 0))
    for _ in range(task.config.horizon):
        watch.step()
    assert watch.episodes == 1 and same(watch.episode.init_state, initial_state(task, 11, 1))
    session = StudioSession("seeding", SessionSettings(input_source="teleop", seed=11))
    try:
        np.testing.assert_array_equal(session.sim.observe(),
                                      task.observe(*_reset_to(task, initial_state(task, 11))))
    finally:
        session.close()


def _reset_to(task, state):
    from backend.sim.env import Simulation

    sim = Simulation(task)
    sim.reset(state)
    return sim.model, sim.data
