"""The tasks through Gymnasium: registered ids, Gymnasium's own env checker (render included),
observations equal to gymnasium-robotics v1 through `gymnasium.make`, task settings as
keyword arguments, rgb_array frames."""

from __future__ import annotations

import re
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import backend.sim  # registers the DexStudio ids
from backend.sim.registration import ENV_IDS
from tests.helpers.server import REPO

REFERENCE_IDS = {"relocate": "AdroitHandRelocate-v1", "door": "AdroitHandDoor-v1",
                 "hammer": "AdroitHandHammer-v1", "pen": "AdroitHandPen-v1"}
# gymnasium-robotics' v1 observation spaces are Box(-inf, inf) too (checked below): the only
# warnings Gymnasium's checker may give for ours are these two.
UNBOUNDED = ("observation space minimum value is -infinity",
             "observation space maximum value is infinity")


@pytest.fixture(scope="module", autouse=True)
def _register_reference():
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)


def test_every_task_is_registered():
    assert ENV_IDS == {"relocate": "DexStudio/Relocate-v1", "door": "DexStudio/Door-v1",
                       "hammer": "DexStudio/Hammer-v1", "pen": "DexStudio/Pen-v1"}
    for env_id in ENV_IDS.values():
        assert env_id in gym.registry
    # The specs say the horizon (tools read it; it was None before): gymnasium-robotics' for
    # relocate, door and hammer; pen's is DAPG's 100 (gymnasium-robotics says 200).
    assert {task: gym.spec(env_id).max_episode_steps for task, env_id in ENV_IDS.items()} \
        == {"relocate": 200, "door": 200, "hammer": 200, "pen": 100}
    for task in ("relocate", "door", "hammer"):
        assert gym.spec(REFERENCE_IDS[task]).max_episode_steps == 200


@pytest.mark.parametrize("task", list(ENV_IDS))
def test_gymnasium_env_checker_passes_with_rendering(task):
    env = gym.make(ENV_IDS[task], render_mode="rgb_array", width=64, height=48)
    reference = gym.make(REFERENCE_IDS[task])
    assert env.observation_space == reference.observation_space
    assert env.action_space.shape == reference.action_space.shape
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=False)
    unexpected = [str(w.message) for w in caught
                  if not any(text in str(w.message) for text in UNBOUNDED)]
    assert not unexpected
    env.reset(seed=3)
    frame = env.render()
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8
    assert frame.std() > 10  # a drawn scene, not a blank buffer
    env.close()
    reference.close()


@pytest.mark.parametrize("task", list(ENV_IDS))
def test_registered_env_observations_equal_gymnasium_robotics_v1(task):
    ours, reference = gym.make(ENV_IDS[task]), gym.make(REFERENCE_IDS[task])
    obs, _ = ours.reset(seed=7)
    ref_obs, _ = reference.reset(seed=7)
    np.testing.assert_allclose(obs, ref_obs, atol=1e-6)
    rng = np.random.default_rng(1)
    for _ in range(60):
        action = rng.uniform(-1, 1, ours.action_space.shape).astype(np.float32)
        obs, *_ = ours.step(action)
        ref_obs, *_ = reference.step(action)
        np.testing.assert_allclose(obs, ref_obs, atol=1e-6)


def test_task_settings_are_keyword_arguments():
    env = gym.make("DexStudio/Door-v1", horizon=5, reward_type="sparse")
    env.reset(seed=0)
    steps = [env.step(env.action_space.sample()) for _ in range(5)]
    assert [s[3] for s in steps] == [False] * 4 + [True]  # truncated at the horizon
    assert "episode_success" in steps[-1][4]
    assert {s[1] for s in steps} <= {-0.1, 10.0}  # the sparse reward
    # The module in the id registers the tasks without importing backend.sim first.
    assert gym.make("backend.sim:DexStudio/Pen-v1").unwrapped.task.config.horizon == 100


def test_bad_keyword_arguments_are_named():
    with pytest.raises(TypeError, match="horizn"):
        gym.make("DexStudio/Relocate-v1", horizn=3)
    with pytest.raises(ValueError, match="horizon"):
        gym.make("DexStudio/Relocate-v1", horizon=0)
    with pytest.raises(ValueError, match="'top_view'"):
        gym.make("DexStudio/Relocate-v1", render_mode="rgb_array", camera_name="top_view")
    with pytest.raises(ValueError, match="width"):
        gym.make("DexStudio/Relocate-v1", render_mode="rgb_array", width=5)
    with pytest.raises(ValueError, match="'human'"):
        backend.sim.env.AdroitEnv("relocate", render_mode="human")


def test_cameras_show_different_views_and_no_render_mode_renders_nothing():
    frames = {}
    for camera in ("studio", "fixed"):
        env = gym.make("DexStudio/Relocate-v1", render_mode="rgb_array", camera_name=camera,
                       width=80, height=60)
        env.reset(seed=0)
        frames[camera] = env.render().astype(int)
        env.close()
    assert np.abs(frames["studio"] - frames["fixed"]).mean() > 10
    plain = gym.make("DexStudio/Relocate-v1")
    plain.reset(seed=0)
    assert plain.render() is None


def _readme_python(section: str) -> str:
    text = (REPO / "docs" / "guide" / "data.md").read_text(encoding="utf-8")
    start = text.index(section)
    end = text.find("\n## ", start + len(section))
    return "\n".join(re.findall(r"```python\n(.*?)```", text[start:end], flags=re.S))


def test_readme_gymnasium_snippet_runs():
    code = _readme_python("## Use the tasks from Gymnasium")
    assert "gymnasium.make" in code and "render_mode" in code
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
