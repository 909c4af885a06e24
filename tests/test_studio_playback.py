"""Watching a run's policy in a session, and the learned-reward field, from stored run artifacts.

The run rows and artifacts are written through the store as a worker would (claim, put
artifact, finish); the policy is the released DAPG relocate expert, so the watched episode
must succeed.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from backend.store.runs import RunSpec
from backend.studio import playback
from backend.studio.session import StudioSession
from backend.studio.settings import SessionSettings
from tests.conftest import POLICIES, require_shared


def _finished_run(store, artifacts: dict[str, bytes], task: str = "relocate") -> int:
    (run_id,) = store.runs.create_many([RunSpec(algo="dapg", task=task, config={}, seed=0,
                                                demo_ids=[], iterations=1, group_id="g")])
    run = store.runs.claim("test-worker", 60.0)
    assert run is not None and run.id == run_id
    for kind, data in artifacts.items():
        store.runs.put_artifact(run_id, "test-worker", kind, 1, data, {}, 60.0)
    store.runs.finish(run_id, "test-worker", "succeeded")
    return run_id


@pytest.fixture
def session(store):
    s = StudioSession("watch", SessionSettings(), store=store)
    yield s
    s.close()


def test_watch_a_run_policy_in_the_session(store, session):
    from backend.learn.export import load_any_policy, policy_bytes

    policy = load_any_policy(require_shared(POLICIES / "relocate-v0.pickle"), obs_dim=39,
                             act_dim=30)
    run_id = _finished_run(store, {"policy_final": policy_bytes(policy, "relocate", {})})
    status = session.watch_run(run_id, "final", seed=1)
    assert session.mode == "watch" and status["run_id"] == run_id
    watch = session.watch
    for _ in range(session.task.config.horizon):
        session.tick()
    assert watch.episodes == 1 and watch.successes == 1  # the expert relocates the ball
    assert session.status()["watch"]["successes"] == 1
    session.go_live()
    assert session.mode == "live" and session.watch is None


def test_watch_refuses_a_run_without_a_policy(store, session):
    from backend.store import NotFound

    run_id = _finished_run(store, {})
    with pytest.raises(NotFound):
        session.watch_run(run_id)
    assert session.mode == "live"


def test_reward_field_from_the_stored_map(store, session):
    grid = {"x": [-0.1, 0.0, 0.1], "y": [-0.1, 0.1], "values": [[1, 2, 3], [4, 5, 6]],
            "target": [0, 0, 0.2], "extent": 0.1}
    run_id = _finished_run(store, {"reward_map": json.dumps({"heatmap": grid}).encode()})
    info = session.show_reward_field(run_id)
    assert info["shown"] and info["source"] == "reward_map" and info["points"] == 6
    points, values = session.reward_field
    target = session.task.target_position(session.sim.model, session.sim.data)
    assert np.allclose(points[:, 2], target[2])  # the 2-D map lies at the target's height
    assert values.tolist() == [1, 2, 3, 4, 5, 6]
    assert session.show_reward_field(None) == {"shown": False} and session.reward_field is None


def test_reward_field_from_the_reward_network(store, session, monkeypatch):
    run_id = _finished_run(store, {})

    def distance_reward(observations):  # stands in for a learned g(s): −‖obj − tgt‖
        return -np.linalg.norm(observations[:, 36:39], axis=1)

    monkeypatch.setattr(playback, "_run_reward_function", lambda *args: distance_reward)
    info = session.show_reward_field(run_id)
    assert info["source"] == "reward_network" and info["points"] == 15 * 15 * 7
    points, values = session.reward_field
    target = session.task.target_position(session.sim.model, session.sim.data)
    best = points[int(np.argmax(values))]
    assert np.allclose(best, target, atol=1e-9)  # the grid's centre is the target itself


def test_reward_network_is_rebuilt_from_an_airl_checkpoint(store, session):
    import torch

    from backend.learn.airl import AIRLDiscriminator
    from backend.learn.configs import AIRLConfig
    from backend.learn.networks import GaussianMLPPolicy
    from backend.learn.state import TrainingState

    cfg = AIRLConfig(state_masking=True)
    disc = AIRLDiscriminator(39, cfg.disc_hidden, session.task.reward_mask_start, seed=0)
    # A checkpoint whose only trained part is the reward network (what the studio reads).
    state = TrainingState(
        algo="airl", task="relocate", config=cfg.to_dict(), iteration=1, samples=0,
        wall_time_s=0.0, policy=GaussianMLPPolicy(39, 30, cfg.policy_hidden).state_dict(),
        numpy_rng={}, torch_rng=torch.get_rng_state(),
        parts={"value": {}, "value_optim": {}, "reward_model": {"network": disc.state_dict()}})
    (run_id,) = store.runs.create_many([RunSpec(algo="airl", task="relocate", config={},
                                                seed=0, demo_ids=[], iterations=1,
                                                group_id="g")])
    store.runs.claim("w", 60.0)
    store.runs.save_checkpoint(run_id, "w", 1, state.to_bytes(), 60.0)
    info = session.show_reward_field(run_id)
    assert info["source"] == "reward_network"
    points, values = session.reward_field
    obs = session.sim.observe()
    target = session.task.target_position(session.sim.model, session.sim.data)
    from backend.learn.reward_maps import observations_for_offsets

    expected = disc.g_value(torch.as_tensor(
        observations_for_offsets(obs, points - target))).detach().numpy()
    assert np.allclose(values, expected)
