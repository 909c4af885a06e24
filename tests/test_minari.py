"""Demos as Minari datasets, through the CLI: `demos export --format minari` writes what
`minari.load_dataset` reads, `demos import` reads it back bit for bit, and reads the layout of
D4RL's Adroit datasets (built here the way D4RL's were, by stepping gymnasium-robotics'
AdroitHandDoor-v1 through the human door demos). Bad datasets are refused by name and store
nothing.
"""

from __future__ import annotations

import json

import gymnasium as gym
import minari
import numpy as np
import pytest
from minari.data_collector import EpisodeBuffer

from backend.cli import main
from backend.store import Store
from backend.store.formats import read_dapg
from backend.store.minari_format import gymnasium_spec
from backend.store.transfer import import_demos
from tests.conftest import DOOR_DEMOS, require_shared

STEP_ARRAYS = ("observations", "actions", "rewards", "goal_achieved", "qpos", "qvel",
               "keypoints", "pso_active", "final_observation")
META = ("demonstrator", "source", "control_mode", "pso_enabled", "pso_settings", "tags",
        "notes", "extra", "success", "length", "score")


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    """A database with 2 synthetic relocate demos (every array: keypoints, PSO, qpos, final
    observation) and the 25 human door demos (no final observation, replayed-from states)."""
    db = tmp_path_factory.mktemp("minari") / "demos.sqlite"
    assert main(["demonstrate", "--task", "relocate", "--episodes", "2", "--pso", "on",
                 "--seed", "0", "--db", str(db)]) == 0
    store = Store.open(db)
    import_demos(store, require_shared(DOOR_DEMOS).read_bytes(), "dapg", "door",
                 demonstrator="dapg-human", tags=["dapg"])
    store.demos.update(1, notes="first synthetic", tags=["synthetic", "checked"])
    store.close()
    return db


@pytest.fixture
def root(tmp_path, monkeypatch):
    """A Minari datasets root of this test's own; nothing may come from ~/.minari."""
    folder = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(folder))
    return folder


def cli(capsys, *args: str, db) -> tuple[int, dict | None, str]:
    """(exit status, last JSON line of stdout or None, stderr) of a `dexstudio` command."""
    code = main([*args, "--db", str(db)])
    out, err = capsys.readouterr()
    lines = out.strip().splitlines()
    return code, json.loads(lines[-1]) if code == 0 else None, err


def same_demo(store_a: Store, id_a: int, store_b: Store, id_b: int) -> None:
    a, b = store_a.demos.load(id_a), store_b.demos.load(id_b)
    for name in STEP_ARRAYS:
        left, right = getattr(a, name), getattr(b, name)
        assert (left is None) == (right is None), name
        if left is not None:
            assert left.dtype == right.dtype and left.shape == right.shape, name
            np.testing.assert_array_equal(left, right, err_msg=name, strict=True)
    assert sorted(a.init_state) == sorted(b.init_state)
    for key in a.init_state:
        np.testing.assert_array_equal(a.init_state[key], b.init_state[key], err_msg=key)
    ra, rb = store_a.demos.get(id_a), store_b.demos.get(id_b)
    for name in META:
        assert getattr(ra, name) == getattr(rb, name), name


@pytest.mark.parametrize("task, dataset_id, count", [
    ("relocate", "dexstudio/relocate/synthetic-v0", 2), ("door", None, 25)])
def test_export_load_import_round_trip(store_path, root, tmp_path, capsys, task, dataset_id, count):
    extra = ["--dataset-id", dataset_id] if dataset_id else []
    code, result, err = cli(capsys, "demos", "export", "--task", task, "--format", "minari",
                            "--out", str(root), *extra, db=store_path)
    assert code == 0, err
    dataset_id = dataset_id or f"dexstudio/{task}/demos-v0"
    assert result["dataset_id"] == dataset_id and result["demos"] == count
    assert result["path"] == str(root / dataset_id)

    # What a researcher gets from Minari itself.
    store = Store.open(store_path)
    records = store.demos.list(task=task)
    dataset = minari.load_dataset(dataset_id)
    assert dataset.total_episodes == count
    assert dataset.total_steps == sum(r.length for r in records)
    assert dataset.env_spec.id == {"relocate": "AdroitHandRelocate-v1",
                                   "door": "AdroitHandDoor-v1"}[task]
    assert dataset.env_spec.max_episode_steps == 200
    assert dataset.observation_space.shape == (39,)
    for record, episode in zip(records, dataset.iterate_episodes(), strict=True):
        demo = store.demos.load(record.id)
        steps = demo.length
        assert episode.observations.shape == (steps + 1, 39)
        np.testing.assert_array_equal(episode.observations[:-1], demo.observations, strict=True)
        np.testing.assert_array_equal(episode.actions, demo.actions, strict=True)
        np.testing.assert_array_equal(episode.rewards, demo.rewards, strict=True)
        assert not episode.terminations.any()
        assert episode.truncations[-1] and not episode.truncations[:-1].any()
        # The success flag: per observation, False at the reset (D4RL's convention).
        assert episode.infos["success"].shape == (steps + 1,) and not episode.infos["success"][0]
        np.testing.assert_array_equal(episode.infos["success"][1:], demo.goal_achieved)
        assert int(episode.infos["success"].sum()) == record.success_steps
        if demo.final_observation is not None:
            np.testing.assert_array_equal(episode.observations[-1], demo.final_observation)
        if demo.keypoints is not None:
            np.testing.assert_array_equal(episode.infos["keypoints"][:-1], demo.keypoints)
            assert np.isnan(episode.infos["keypoints"][-1]).all()  # not recorded
    attributes = next(dataset.storage.get_episode_metadata([0]))
    state = attributes["options"]["initial_state_dict"]  # what env.reset(options=...) takes
    assert sorted(state) == sorted(store.demos.load(records[0].id).init_state)

    # Back in, into another database: the same demos, bit for bit.
    other_db = tmp_path / "other.sqlite"
    code, imported, err = cli(capsys, "demos", "import", str(root / dataset_id), db=other_db)
    assert code == 0, err
    assert imported["task"] == task and imported["dataset_id"] == dataset_id
    other = Store.open(other_db)
    for record, new_id in zip(records, imported["ids"], strict=True):
        same_demo(store, record.id, other, new_id)

    # By id from the Minari root, too; tags given on the command line are added.
    code, again, err = cli(capsys, "demos", "import", dataset_id, "--tag", "again", db=other_db)
    assert code == 0, err
    assert len(again["ids"]) == count and "again" in other.demos.get(again["ids"][0]).tags


def test_gymnasium_spec_is_gymnasium_robotics_registration():
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    for task, horizon in (("relocate", 200), ("door", 200), ("hammer", 200), ("pen", 100)):
        ours = gymnasium_spec(task)
        registered = gym.spec(ours.id)
        assert (ours.entry_point, ours.kwargs) == (registered.entry_point, registered.kwargs)
        assert ours.max_episode_steps == horizon


# ====================================================================== D4RL's layout
def d4rl_door_human(root, demos: int = 4) -> str:
    """A dataset in the layout of Minari's `D4RL/door/human-v2`: the human door demos stepped
    through gymnasium-robotics' AdroitHandDoor-v1 from their initial states, recording what
    its DataCollector records (reset observation, each step's observation, reward, flags and
    info; success False at the reset; the reset options in the episode metadata)."""
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    env = gym.make("AdroitHandDoor-v1", max_episode_steps=300)
    buffers = []
    for i, demo in enumerate(read_dapg(require_shared(DOOR_DEMOS).read_bytes(), "door")[:demos]):
        traj = demo.trajectory
        options = {"initial_state_dict": {k: traj.init_state[k]
                                          for k in ("qpos", "qvel", "door_body_pos")}}
        observation, _ = env.reset(seed=i, options=options)
        observations, rewards, success = [observation], [], [False]
        for action in traj.actions.astype(np.float32):  # D4RL stores float32 actions
            observation, reward, _, _, info = env.step(action)
            observations.append(observation)
            rewards.append(reward)
            success.append(info["success"])
        steps = traj.length
        buffers.append(EpisodeBuffer(
            id=i, seed=i, options=options, observations=np.array(observations),
            actions=traj.actions.astype(np.float32), rewards=np.array(rewards),
            terminations=np.zeros(steps, bool), truncations=np.arange(steps) == steps - 1,
            infos={"success": np.array(success)}))
    with pytest.warns(UserWarning):  # Minari's advice on the fields D4RL left empty
        minari.create_dataset_from_buffers("D4RL/door/human-v2", buffers, env=env,
                                           author="Rodrigo de Lazcano", data_format="hdf5")
    env.close()
    return "D4RL/door/human-v2"


def test_import_of_the_d4rl_adroit_layout(root, tmp_path, capsys):
    dataset_id = d4rl_door_human(root)
    dataset = minari.load_dataset(dataset_id)
    db = tmp_path / "d4rl.sqlite"
    code, result, err = cli(capsys, "demos", "import", dataset_id, db=db)  # no --task: its env's
    assert code == 0, err
    assert result["task"] == "door" and len(result["ids"]) == 4
    store = Store.open(db)
    for new_id, episode in zip(result["ids"], dataset.iterate_episodes(), strict=True):
        demo, record = store.demos.load(new_id), store.demos.get(new_id)
        np.testing.assert_array_equal(demo.observations, episode.observations[:-1])
        np.testing.assert_array_equal(demo.final_observation, episode.observations[-1])
        np.testing.assert_array_equal(demo.actions, episode.actions)  # float32 → float64, exact
        np.testing.assert_array_equal(demo.goal_achieved, episode.infos["success"][1:])
        assert sorted(demo.init_state) == ["door_body_pos", "qpos", "qvel"]
        assert record.source == "import" and record.demonstrator == "minari:D4RL/door/human-v2"
        assert record.extra == {"minari": {"dataset_id": dataset_id, "episode": int(episode.id)}}
        assert demo.qpos is None and demo.keypoints is None


# ====================================================================== bad input
def test_bad_datasets_are_refused_by_name_and_store_nothing(store_path, root, tmp_path, capsys):
    db = tmp_path / "target.sqlite"
    import_demos(Store.open(db), require_shared(DOOR_DEMOS).read_bytes(), "dapg", "door")
    before = Store.open(db).demos.count()

    def refused(*args: str) -> str:
        code, _, err = cli(capsys, "demos", "import", *args, db=db)
        assert code == 2
        assert Store.open(db).demos.count() == before  # nothing stored, nothing lost
        return err

    # Nothing there (a folder, or an id the local root does not have): nothing downloaded.
    assert "no Minari dataset at 'nowhere/human-v0'" in refused("nowhere/human-v0")
    assert "no Minari dataset at" in refused(str(tmp_path / "missing"), "--format", "minari")

    # Another env: CartPole, 4-d observations.
    env = gym.make("CartPole-v1")
    observation, _ = env.reset(seed=0)
    observations, actions = [observation], []
    for _ in range(5):
        actions.append(env.action_space.sample())
        observations.append(env.step(actions[-1])[0])
    with pytest.warns(UserWarning):
        minari.create_dataset_from_buffers("other/cartpole-v0", [EpisodeBuffer(
            observations=np.array(observations), actions=np.array(actions),
            rewards=np.ones(5), terminations=np.zeros(5, bool), truncations=np.ones(5, bool),
            infos={})], env=env, data_format="hdf5")
    assert "env 'CartPole-v1' is none of our tasks'" in refused("other/cartpole-v0")

    # No env spec, and observations of another size than the task's.
    with pytest.warns(UserWarning):
        minari.create_dataset_from_buffers("other/small-v0", [EpisodeBuffer(
            observations=np.zeros((6, 17)), actions=np.zeros((5, 30)), rewards=np.zeros(5),
            terminations=np.zeros(5, bool), truncations=np.ones(5, bool), infos={})],
            observation_space=gym.spaces.Box(-np.inf, np.inf, (17,)),
            action_space=gym.spaces.Box(-1, 1, (30,)), data_format="hdf5")
    err = refused("other/small-v0", "--task", "relocate")
    assert "observations have 17 dims, the task has 39" in err
    assert "names no env: give its task" in refused("other/small-v0")

    # Ours, imported as another task.
    code, _, err = cli(capsys, "demos", "export", "--task", "door", "--format", "minari",
                       "--out", str(root), "--demos", "ids:26,27", db=store_path)
    assert code == 0, err
    err = refused("dexstudio/door/demos-v0", "--task", "relocate")
    assert "recorded in AdroitHandDoor-v1 (task 'door'), imported as 'relocate'" in err

    # One bad episode among good ones (an initial state of another task): none is stored.
    good = minari.load_dataset("dexstudio/door/demos-v0")
    buffers = [EpisodeBuffer(observations=e.observations, actions=e.actions, rewards=e.rewards,
                             terminations=e.terminations, truncations=e.truncations,
                             infos=e.infos, options={"initial_state_dict": state})
               for e, state in zip(good.iterate_episodes(), (
                   {"qpos": np.zeros(30), "qvel": np.zeros(30), "door_body_pos": np.zeros(3)},
                   {"qpos": np.zeros(30), "qvel": np.zeros(30), "obj_pos": np.zeros(3)}),
                                   strict=True)]
    with pytest.warns(UserWarning):
        minari.create_dataset_from_buffers("other/door-mixed-v0", buffers,
                                           env=gymnasium_spec("door"), data_format="hdf5")
    assert "obj_pos" in refused("other/door-mixed-v0")


def test_export_refuses_an_existing_dataset_and_a_bad_id(store_path, root, capsys):
    args = ("demos", "export", "--task", "door", "--format", "minari", "--out", str(root),
            "--demos", "ids:26")
    code, _, err = cli(capsys, *args, db=store_path)
    assert code == 0, err
    written = sorted(p.stat().st_mtime_ns for p in (root / "dexstudio/door/demos-v0").rglob("*"))
    code, _, err = cli(capsys, *args, db=store_path)
    assert code == 2 and "'dexstudio/door/demos-v0' already exists" in err
    assert sorted(p.stat().st_mtime_ns
                  for p in (root / "dexstudio/door/demos-v0").rglob("*")) == written
    assert not [p for p in root.iterdir() if p.name.startswith(".")]  # no half-written folder
    code, _, err = cli(capsys, *args[:-2], "--dataset-id", "../escape", db=store_path)
    assert code == 2 and "bad Minari dataset id '../escape'" in err
    code, _, err = cli(capsys, "demos", "export", "--task", "door", "--format", "npz", "-o",
                       str(root / "x.npz"), "--dataset-id", "a/b-v0", db=store_path)
    assert code == 2 and "--format minari" in err
