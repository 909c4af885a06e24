"""Every algorithm on every task for two tiny iterations; checkpoint/resume gives bitwise the
same metrics as an uninterrupted run; reward maps and the fixed-reward evaluation."""

from __future__ import annotations

import io
from functools import cache

import numpy as np
import pytest
import torch

from backend.learn.airl import AIRLReward, state_reward_fn
from backend.learn.base import METRIC_KEYS
from backend.learn.configs import ALGORITHMS, NPGConfig, make_config
from backend.learn.networks import GaussianMLPPolicy
from backend.learn.reward_maps import (
    observations_for_offsets,
    reference_observation,
    reward_map_xy,
    reward_vs_distance,
)
from backend.learn.state import TrainingState
from backend.learn.training import (
    discriminator_from_state,
    fixed_reward_evaluation,
    policy_from_state,
    run_training,
)
from backend.sim import tasks
from backend.sim.env import Simulation
from backend.sim.sampler import SerialSampler
from backend.store.formats import read_dapg
from tests.conftest import DOOR_DEMOS

TASKS = ("relocate", "door", "hammer", "pen")
HORIZON = 10


@cache
def tiny_task(name: str):
    return tasks.load(name, horizon=HORIZON, success_steps=2)


@cache
def tiny_demos(name: str):
    if name == "door":  # the real human demos (conftest: missing shared data is a failure)
        parsed = read_dapg(DOOR_DEMOS.read_bytes(), "door")[:2]
        return tuple(d.trajectory.slice(0, 40) for d in parsed)
    task = tiny_task(name)
    policy = GaussianMLPPolicy(task.obs_dim, task.act_dim, seed=5)
    return tuple(SerialSampler(task).sample(policy.snapshot(), 2, seed=9))


def tiny_overrides(algo: str, **extra):
    values = {"eval_episodes": 1, "seed": 3}
    if algo == "bc":
        values.update(epochs=2, batch_size=16)
    else:
        values.update(iterations=2, trajectories=3, vf_epochs=1, vf_batch_size=16, cg_iters=3)
    if algo in ("dapg", "airl", "gcl"):
        values.update(bc_epochs=1, bc_batch_size=16)
    if algo in ("airl", "gail"):
        values.update(disc_steps=2, disc_batch_size=8)
    if algo == "gcl":
        values.update(cost_steps=2, cost_warmup_steps=1, demo_batch=2, sample_batch=2)
    values.update(extra)
    return values


@pytest.mark.parametrize("task_name", TASKS)
@pytest.mark.parametrize("algo", ALGORITHMS)
def test_smoke_every_algorithm_on_every_task(algo: str, task_name: str) -> None:
    task = tiny_task(task_name)
    extra = {}
    if algo == "airl":  # every extension on where the task allows it
        extra = {"state_masking": True, "normalise_reward": True, "noise_samples": True,
                 "exploration_temperature": 0.5, "augment": task.augmentation is not None}
    if algo == "gcl":  # both of the paper's regularisers, a masked cost
        extra = {"state_masking": True, "lcr_weight": 0.1, "mono_weight": 0.1,
                 "normalise_reward": True}
    cfg = make_config(algo, tiny_overrides(algo, **extra))
    seen, states = [], []
    result = run_training(algo, cfg, task, list(tiny_demos(task_name)), SerialSampler(task),
                          progress=seen.append, checkpoint=states.append)
    assert [m["iteration"] for m in seen] == [1, 2]
    for record in seen:
        assert set(record) == set(METRIC_KEYS)
        assert 0.0 <= record["success_rate"] <= 1.0
        assert np.isfinite(record["entropy"]) and record["wall_time_s"] >= 0
    if algo != "bc":
        assert seen[-1]["samples"] == 2 * 3 * HORIZON
        assert np.isfinite(seen[-1]["kl"]) and np.isfinite(seen[-1]["return_mean"])
    if algo in ("airl", "gail", "gcl"):
        assert seen[-1]["disc_loss"] is not None and seen[-1]["learned_reward_mean"] is not None
    if algo == "gcl":
        assert seen[-1]["cost_lcr"] is not None and seen[-1]["cost_mono"] is not None
    assert states and states[-1].iteration == 2
    obs = np.zeros((1, task.obs_dim))
    assert np.all(np.isfinite(result.policy.mean_action(obs)))


def _roundtrip(state: TrainingState) -> TrainingState:
    return TrainingState.from_bytes(state.to_bytes())


@pytest.mark.parametrize("algo", ["bc", "dapg", "airl", "gail", "gcl"])
def test_resume_gives_bitwise_equal_metrics(algo: str) -> None:
    task = tiny_task("relocate")
    demos = list(tiny_demos("relocate"))
    extra = {"checkpoint_every": 2}
    if algo == "bc":
        extra.update(epochs=4)
    else:
        extra.update(iterations=4)
    if algo == "airl":
        extra.update(state_masking=True, normalise_reward=True, norm_beta=0.1, augment=True,
                     noise_samples=True, exploration_temperature=0.3,
                     generator_updates_max=2, generator_ramp_iterations=2)
    cfg = make_config(algo, tiny_overrides(algo, **extra))
    full, states = [], []
    whole = run_training(algo, cfg, task, demos, SerialSampler(task), progress=full.append,
                         checkpoint=states.append)
    mid = _roundtrip(states[0])
    assert mid.iteration == 2
    resumed = []
    rest = run_training(algo, cfg, task, demos, SerialSampler(task), progress=resumed.append,
                        resume_from=mid)

    def strip(records):
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in records]

    assert strip(resumed) == strip(full[2:])
    restored = policy_from_state(_roundtrip(whole.state))
    assert torch.equal(restored.flat_parameters(), whole.policy.flat_parameters())
    if algo == "airl":
        disc = discriminator_from_state(whole.state, task)
        obs = np.random.default_rng(0).normal(size=(3, task.obs_dim))
        np.testing.assert_array_equal(state_reward_fn(disc)(obs),
                                      whole.reward_model.state_reward(obs))
    assert torch.equal(rest.policy.flat_parameters(), whole.policy.flat_parameters())
    assert [m["iteration"] for m in rest.history] == [1, 2, 3, 4]


def test_training_state_reads_the_stored_layout_and_names_what_is_wrong(tmp_path) -> None:
    task = tiny_task("relocate")
    cfg = make_config("bc", tiny_overrides("bc", epochs=1))
    states: list[TrainingState] = []
    run_training("bc", cfg, task, list(tiny_demos("relocate")), SerialSampler(task),
                 checkpoint=states.append)
    stored = states[-1].to_dict()
    # The flat layout checkpoints have always had; BC states before TrainingState had no
    # initial_metrics key.
    assert stored["format"] == "dexstudio-train-state" and stored["version"] == 1
    assert "optimiser" in stored and "parts" not in stored
    legacy = {k: v for k, v in stored.items() if k != "initial_metrics"}
    buffer = io.BytesIO()
    torch.save(legacy, buffer)
    (tmp_path / "old.pt").write_bytes(buffer.getvalue())
    loaded = TrainingState.load(tmp_path / "old.pt")
    assert loaded.iteration == 1 and loaded.initial_metrics is None
    assert torch.equal(loaded.policy_module().flat_parameters(),
                       states[-1].policy_module().flat_parameters())
    # save() then load() gives the same state back
    states[-1].save(tmp_path / "new.pt")
    again = TrainingState.load(tmp_path / "new.pt")
    assert again.history == states[-1].history and again.numpy_rng == states[-1].numpy_rng
    assert all(torch.equal(again.policy[k], v) for k, v in states[-1].policy.items())
    assert not list(tmp_path.glob(".*.tmp"))
    with pytest.raises(ValueError, match="optimiser"):
        TrainingState.from_dict({k: v for k, v in stored.items() if k != "optimiser"})
    with pytest.raises(ValueError, match="version 7"):
        TrainingState.from_dict({**stored, "version": 7})
    with pytest.raises(ValueError, match="'sac'"):
        TrainingState.from_dict({**stored, "algo": "sac"})
    with pytest.raises(ValueError, match="not a DexStudio training state"):
        TrainingState.from_dict({"policy": {}})


def test_resume_refuses_other_algorithm_or_task() -> None:
    task = tiny_task("relocate")
    cfg = make_config("npg", tiny_overrides("npg", iterations=1))
    states = []
    run_training("npg", cfg, task, [], SerialSampler(task), checkpoint=states.append)
    with pytest.raises(ValueError, match="task"):
        run_training("npg", cfg, tiny_task("pen"), [], SerialSampler(tiny_task("pen")),
                     resume_from=states[0])
    with pytest.raises(TypeError):
        run_training("dapg", cfg, task, [], SerialSampler(task))


# ----------------------------------------------------------------------------- reward maps
def _airl_reward() -> AIRLReward:
    task = tiny_task("relocate")
    cfg = make_config("airl", tiny_overrides("airl", state_masking=True))
    return AIRLReward(cfg, task, list(tiny_demos("relocate")))


def test_reward_map_recomputes_relocate_observation_consistently() -> None:
    task = tasks.load("relocate")
    state = task.sample_initial_state(np.random.default_rng(0))
    reference = reference_observation(task, state)
    offsets = np.array([[0.05, -0.1, 0.0], [-0.2, 0.15, 0.0]])
    # the palm stays put: compare with the simulator, object placed at target + offset
    computed = observations_for_offsets(reference, offsets, hold_object=False)
    for offset, obs in zip(offsets, computed, strict=True):
        moved = dict(state, obj_pos=state["target_pos"] + offset)
        physical = Simulation(task).reset(moved)
        np.testing.assert_allclose(obs, physical, atol=1e-9)
    held = observations_for_offsets(reference, offsets, hold_object=True)
    np.testing.assert_allclose(held[:, 30:33], np.repeat(reference[None, 30:33], 2, 0))
    np.testing.assert_allclose(held[:, 36:39], offsets)


def test_reward_map_arrays() -> None:
    task = tasks.load("relocate")
    reference = reference_observation(task, task.sample_initial_state(np.random.default_rng(1)))

    def distance_reward(obs):  # a known reward: −‖obj − tgt‖
        return -np.linalg.norm(obs[:, 36:39], axis=1)

    grid = reward_map_xy(distance_reward, reference, extent=0.2, resolution=21)
    assert grid["values"].shape == (21, 21) and grid["x"].shape == (21,)
    assert np.unravel_index(np.argmax(grid["values"]), (21, 21)) == (10, 10)
    curve = reward_vs_distance(distance_reward, reference, max_distance=0.3, points=7)
    np.testing.assert_allclose(curve["mean"], -curve["distance"], atol=1e-12)
    learned = reward_map_xy(_airl_reward(), reference, resolution=5)
    assert learned["values"].shape == (5, 5) and np.all(np.isfinite(learned["values"]))
    with pytest.raises(ValueError, match="relocate"):
        reward_map_xy(distance_reward, np.zeros(39), task="door")


def test_fixed_reward_evaluation_reports_true_return() -> None:
    task = tiny_task("relocate")
    reward = _airl_reward()
    cfg = NPGConfig(iterations=2, trajectories=3, vf_epochs=1, eval_episodes=1, cg_iters=3)
    out = fixed_reward_evaluation(reward, task, SerialSampler(task), cfg)
    assert len(out["true_return_curve"]) == 2
    assert out["true_return_max"] == max(out["true_return_curve"])
    assert out["table_5_1_figure"] == pytest.approx(np.mean(out["best_return_curve"]))
    pairs = list(zip(out["best_return_curve"], out["true_return_curve"], strict=True))
    assert all(best >= mean for best, mean in pairs)
    assert any(best > mean for best, mean in pairs)  # the batch's best episode, not its mean
    assert np.isfinite(out["true_return_last"])


def test_airl_schedule_and_exploration_temperature() -> None:
    task = tiny_task("relocate")
    cfg = make_config("airl", tiny_overrides("airl", exploration_temperature=0.5,
                                             generator_updates_max=4,
                                             generator_ramp_iterations=150))
    reward = AIRLReward(cfg, task, list(tiny_demos("relocate")))
    assert [reward.generator_updates(i) for i in (0, 49, 50, 100, 150, 1000)] == [1, 1, 2, 3, 4, 4]
    # thesis eq. 4.8-4.9: log σ · (1 + 0.95^i · T)
    assert reward.log_std_scale(0) == pytest.approx(1.5)
    assert reward.log_std_scale(10) == pytest.approx(1 + 0.95 ** 10 * 0.5)
    policy = GaussianMLPPolicy(39, 30, init_log_std=-1.0)
    np.testing.assert_allclose(policy.snapshot(reward.log_std_scale(0)).std, np.exp(-1.5))
    assert AIRLReward(make_config("airl", tiny_overrides("airl")), task,
                      list(tiny_demos("relocate"))).log_std_scale(3) == 1.0


def test_dapg_bc_pretraining_sets_transforms_and_log_std_like_the_released_job_script() -> None:
    # hand_dapg job_script.py: BC(set_transforms=False), then compute/set_transformations and
    # set_variance_with_data(out_scale), i.e. log σ = log(std of the demo actions) (set, not
    # added to a non-zero initial log σ), then MSE epochs that leave log σ alone.
    from backend.learn import base, bc
    from backend.learn.base import DemoArrays

    task = tiny_task("door")
    data = DemoArrays.from_trajectories(tiny_demos("door"), task.obs_dim, task.act_dim)
    policy = GaussianMLPPolicy(task.obs_dim, task.act_dim, init_log_std=-0.7, seed=1)
    bc.pretrain(policy, data, epochs=1, lr=1e-3, batch_size=16, rng=base.make_rng(0))
    expected = np.maximum(np.log(data.actions.std(0) + 1e-12), policy.min_log_std)
    np.testing.assert_allclose(policy.log_std.detach().numpy(), expected)
    np.testing.assert_allclose(policy.out_shift.numpy(), data.actions.mean(0))
    plain = GaussianMLPPolicy(task.obs_dim, task.act_dim, init_log_std=-0.7, seed=1)
    bc.pretrain(plain, data, epochs=1, lr=1e-3, batch_size=16, rng=base.make_rng(0),
                transforms=False)
    np.testing.assert_allclose(plain.log_std.detach().numpy(), -0.7)
    np.testing.assert_allclose(plain.in_scale.numpy(), 1.0)


def test_airl_discriminator_warmup_steps_only_in_the_first_update() -> None:
    from backend.learn.base import EpisodeBatch

    task = tiny_task("relocate")
    demos = list(tiny_demos("relocate"))
    cfg = make_config("airl", tiny_overrides("airl", disc_steps=2, disc_warmup_steps=5,
                                             disc_min_loss=0.0))
    reward = AIRLReward(cfg, task, demos)
    policy = GaussianMLPPolicy(task.obs_dim, task.act_dim, seed=0)
    batch = EpisodeBatch.from_trajectories(demos)

    def adam_steps() -> int:
        states = reward.optimiser.state.values()
        return int(max(float(s["step"]) for s in states)) if states else 0

    assert reward.update(batch, policy, 0)["disc_updated"]
    assert adam_steps() == 7  # disc_steps + the warm-up
    reward.update(batch, policy, 1)
    assert adam_steps() == 9  # later updates: disc_steps only


def test_airl_disc_input_norm_standardises_the_masked_expert_inputs() -> None:
    task = tiny_task("relocate")
    demos = list(tiny_demos("relocate"))
    plain = AIRLReward(make_config("airl", tiny_overrides("airl", state_masking=True,
                                                         disc_input_norm=False)), task, demos)
    np.testing.assert_array_equal(plain.discriminator.in_scale.numpy(), 1.0)
    cfg = make_config("airl", tiny_overrides("airl", state_masking=True, disc_input_norm=True))
    reward = AIRLReward(cfg, task, demos)
    expert = reward.expert.observations[:, task.reward_mask_start:]
    np.testing.assert_allclose(reward.discriminator.in_shift.numpy(), expert.mean(0))
    np.testing.assert_allclose(reward.discriminator.in_scale.numpy(), expert.std(0))
