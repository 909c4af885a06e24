"""Our tasks against gymnasium-robotics v1 and an independent recomputation of DAPG's rewards."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from backend.sim.env import AdroitEnv
from backend.sim.tasks import StateError, default_config, load, task_class, task_names

# What each task names as its gymnasium-robotics twin (Minari exports record it as the env):
# the conformance checks below are what make that claim true.
GYM_IDS = {name: task_class(name).gymnasium_id for name in task_names()}


@pytest.fixture(scope="module", autouse=True)
def _register():
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)


def dapg_reward(task: str, ref) -> tuple[float, bool]:
    """The mj_envs (DAPG) dense reward recomputed from the reference env's own sim data."""
    d, n = ref.data, ref._model_names
    site = lambda name: d.site_xpos[n.site_name2id[name]]  # noqa: E731
    body = lambda name: d.xpos[n.body_name2id[name]]  # noqa: E731
    if task == "relocate":
        obj, palm, tgt = body("Object"), site("S_grasp"), site("target")
        r = -0.1 * np.linalg.norm(palm - obj)
        if obj[2] > 0.04:
            r += 1.0 - 0.5 * np.linalg.norm(palm - tgt) - 0.5 * np.linalg.norm(obj - tgt)
        dist = np.linalg.norm(obj - tgt)
        r += 10.0 * (dist < 0.1) + 20.0 * (dist < 0.05)
        return r, dist < 0.1
    if task == "door":
        hinge = d.qpos[ref.door_hinge_addrs]
        r = -0.1 * np.linalg.norm(site("S_grasp") - site("S_handle"))
        r += -0.1 * (hinge - 1.57) ** 2 - 1e-5 * np.sum(d.qvel ** 2)
        r += 2 * (hinge > 0.2) + 8 * (hinge > 1.0) + 10 * (hinge > 1.35)
        return r, hinge >= 1.35
    if task == "hammer":
        ham, palm, head = body("Object"), site("S_grasp"), site("tool")
        nail, goal = site("S_target"), site("nail_goal")
        dist = np.linalg.norm(nail - goal)
        r = -0.1 * np.linalg.norm(palm - ham) - np.linalg.norm(head - nail) - 10 * dist
        r -= 1e-2 * np.linalg.norm(d.qvel)
        r += 2 * (ham[2] > 0.04 and head[2] > 0.04) + 25 * (dist < 0.02) + 75 * (dist < 0.01)
        return r, dist < 0.01
    obj = body("Object")
    dist = np.linalg.norm(obj - site("eps_ball"))
    o = (site("object_top") - site("object_bottom")) / ref.pen_length
    t = (site("target_top") - site("target_bottom")) / ref.tar_length
    sim_ = float(np.dot(o, t))
    r = -dist + sim_ + 10 * (dist < 0.075 and sim_ > 0.9) + 50 * (dist < 0.075 and sim_ > 0.95)
    r -= 5 * (obj[2] < 0.075)
    return r, dist < 0.075 and sim_ > 0.95


@pytest.mark.parametrize("task", task_names())
def test_observations_and_rewards_match_reference(task):
    ref = gym.make(GYM_IDS[task]).unwrapped
    ours = AdroitEnv(task)
    ref_obs, _ = ref.reset(seed=11)
    obs, _ = ours.reset(seed=11)  # same seed → same reset draw (gymnasium's generator order)
    np.testing.assert_allclose(obs, ref_obs, atol=1e-6)
    np.testing.assert_allclose(ours.get_state()["qpos"], ref.get_env_state()["qpos"], atol=1e-12)
    rng = np.random.default_rng(0)
    goals = 0
    for _ in range(200):
        action = rng.uniform(-1.0, 1.0, ours.task.act_dim)
        ref_obs, _, _, _, _ = ref.step(action)
        obs, reward, terminated, truncated, info = ours.step(action)
        np.testing.assert_allclose(obs, ref_obs, atol=1e-6)
        expected, goal = dapg_reward(task, ref)
        assert reward == pytest.approx(float(expected), abs=1e-9)
        assert info["goal_achieved"] == bool(goal)
        goals += int(goal)
        assert not terminated
    assert truncated  # 200 steps reach every horizon (pen: 100)


@pytest.mark.parametrize("task", task_names())
@pytest.mark.parametrize(("reward_type", "control"),
                         [("dense", "position"), ("sparse", "position"), ("dense", "velocity")])
def test_batched_rows_equal_single_simulation_values(task, reward_type, control):
    """The batched samplers compute observations and rewards from MDP rows of many
    simulations at once; each row gives bitwise what observe()/reward() give for its own
    simulation, whatever the batch (the same-seed guarantee of the samplers rests on it)."""
    envs = [AdroitEnv(task, reward_type=reward_type, control=control) for _ in range(9)]
    rng = np.random.default_rng(4)
    for k, env in enumerate(envs):
        env.reset(seed=k)
        for _ in range(10 + 5 * k):  # different states, some in contact
            env.step(rng.uniform(-1.0, 1.0, env.task.act_dim))
    t = envs[0].task
    rows = np.stack([t.mdp_row(env.sim.model, env.sim.data) for env in envs])
    for env in envs:
        assert env.task.mdp_size == rows.shape[1]
    obs, rewards, goals = t.observe_rows(rows), *t.reward_rows(rows)
    for j, env in enumerate(envs):
        np.testing.assert_array_equal(obs[j], env.task.observe(env.sim.model, env.sim.data))
        reward, goal = env.task.reward(env.sim.model, env.sim.data)
        assert (rewards[j], goals[j]) == (reward, goal)
    for start, stop in ((1, 4), (3, 9), (8, 9)):  # sub-batches at other offsets
        np.testing.assert_array_equal(t.observe_rows(rows[start:stop]), obs[start:stop])
        sub_rewards, sub_goals = t.reward_rows(rows[start:stop])
        np.testing.assert_array_equal(sub_rewards, rewards[start:stop])
        np.testing.assert_array_equal(sub_goals, goals[start:stop])


def test_relocate_reward_sign_differs_from_gymnasium_bug():
    """gymnasium-robotics 1.4.2 adds +0.1·‖palm−obj‖; DAPG subtracts it."""
    ref = gym.make("AdroitHandRelocate-v1").unwrapped
    ours = AdroitEnv("relocate")
    ref.reset(seed=1)
    ours.reset(seed=1)
    action = np.zeros(30)
    _, ref_r, *_ = ref.step(action)
    _, r, *_ = ours.step(action)
    palm_obj = np.linalg.norm(ours.sim.data.site_xpos[ours.task.grasp_site]
                              - ours.sim.data.xpos[ours.task.obj_body])
    assert ref_r == pytest.approx(0.1 * palm_obj)
    assert r == pytest.approx(-0.1 * palm_obj)


@pytest.mark.parametrize("task", task_names())
def test_state_round_trip_and_bad_states(task):
    env = AdroitEnv(task)
    env.reset(seed=3)
    for _ in range(5):
        env.step(env.action_space.sample())
    state = env.get_state()
    # After mj_step the kinematics lag qpos by one physics step (as in gymnasium), so compare
    # against the same state re-set on the original env.
    expected = env.set_state(state)
    other = AdroitEnv(task)
    other.reset(seed=99)
    np.testing.assert_allclose(other.set_state(state), expected, atol=1e-12)
    for key, value in other.get_state().items():
        np.testing.assert_allclose(value, state[key], atol=1e-12)
    with pytest.raises(StateError, match="missing"):
        other.set_state({k: v for k, v in state.items() if k != "qvel"})
    with pytest.raises(StateError, match="unknown"):
        other.set_state({**state, "bogus": np.zeros(3)})
    with pytest.raises(StateError, match="shape"):
        other.set_state({**state, "qpos": np.zeros(3)})


def test_gymnasium_accepts_our_states():
    """Our init_state_dict is exactly the format gymnasium-robotics' set_env_state takes."""
    ref = gym.make("AdroitHandRelocate-v1").unwrapped
    ours = AdroitEnv("relocate")
    ours.reset(seed=5)
    state = ours.get_state()
    ref.reset(seed=0, options={"initial_state_dict": state})
    np.testing.assert_allclose(ref._get_obs(), ours.sim.observe(), atol=1e-9)


def test_registry():
    assert set(task_names()) == {"relocate", "door", "hammer", "pen"}
    assert default_config("pen").horizon == 100
    assert load("relocate", horizon=50).config.horizon == 50
    with pytest.raises(KeyError, match="unknown task"):
        load("juggle")
    with pytest.raises(KeyError, match="unknown task setting"):
        load("relocate", horizn=5)
    with pytest.raises(ValueError, match="horizon"):
        load("relocate", horizon=0)


@pytest.mark.parametrize("name", ["relocate", "door", "hammer", "pen"])
def test_observation_fields_tile_the_observation(name):
    """Every observation column belongs to exactly one named field (what code outside the
    task uses instead of index ranges), and the plotted series name existing fields."""
    from backend.sim.tasks import task_class

    cls = task_class(name)
    covered = np.zeros(cls.obs_dim, dtype=int)
    for part in cls.obs_fields.values():
        covered[part] += 1
    assert covered.tolist() == [1] * cls.obs_dim
    for field, kind in cls.demo_plot_fields.values():
        assert field in cls.obs_fields and kind in ("norm", "value")
    series = cls.demo_series(np.ones((5, cls.obs_dim)))
    assert set(series) == set(cls.demo_plot_fields)
    assert all(values.shape == (5,) for values in series.values())
