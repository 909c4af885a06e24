"""Importing the released DAPG (mjrl) policies with the restricted unpickler, refusing anything
else, the imported relocate expert's success rate, and the train/eval/policies CLI."""

from __future__ import annotations

import json
import os
import pickle
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

from backend.cli import main
from backend.core.safe_pickle import UnsafePickleError, restricted_loads
from backend.learn.evaluation import evaluate, evaluate_both
from backend.learn.mjrl_import import _MJRL_GLOBALS, InertObject, import_mjrl_policy
from backend.sim import tasks
from backend.sim.sampler import ThreadedSampler
from backend.store.formats import read_dapg
from tests.conftest import DOOR_DEMOS, POLICIES, require_shared

# CI has ../shared beside the checkout: missing data fails (in conftest), it is not skipped.
needs_data = pytest.mark.usefixtures("_shared_data")


@pytest.fixture
def _shared_data() -> None:
    require_shared(POLICIES)
    require_shared(DOOR_DEMOS)


class _Evil:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _Getattr:
    def __reduce__(self):
        return (getattr, (OrderedDict, "fromkeys"))  # both allowed names, a disallowed use


def test_restricted_unpickler_refuses_and_runs_nothing(tmp_path) -> None:
    marker = tmp_path / "pwned"
    payload = pickle.dumps(_Evil(str(marker)))
    with pytest.raises(UnsafePickleError, match="system"):
        restricted_loads(payload, _MJRL_GLOBALS)
    assert not marker.exists()
    # an allowed name (builtins.getattr) used in a way the importer does not allow: refused
    with pytest.raises(UnsafePickleError):
        restricted_loads(pickle.dumps(_Getattr()), _MJRL_GLOBALS)
    with pytest.raises(UnsafePickleError):
        import_mjrl_policy(_write(tmp_path / "evil.pickle", payload))
    assert not marker.exists()


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


@needs_data
@pytest.mark.parametrize("name", ["relocate", "door", "hammer", "pen"])
def test_import_released_policies(name: str) -> None:
    task = tasks.load(name)
    path = POLICIES / f"{name}-v0.pickle"
    policy = import_mjrl_policy(path, obs_dim=task.obs_dim, act_dim=task.act_dim)
    # the mjrl forward pass computed by hand from the recorded (inert) state
    root = restricted_loads(path.read_bytes(), _MJRL_GLOBALS)
    net = root.get("model")
    layers = [m.get("_parameters") for m in net.get("_modules")["fc_layers"].get("_modules").values()]
    obs = np.random.default_rng(0).normal(size=(4, task.obs_dim))
    h = (obs - net.get("in_shift").double().numpy()) / (net.get("in_scale").double().numpy() + 1e-8)
    for i, p in enumerate(layers):
        h = h @ p["weight"].double().numpy().T + p["bias"].double().numpy()
        if i < len(layers) - 1:
            h = np.tanh(h)
    expected = h * net.get("out_scale").double().numpy() + net.get("out_shift").double().numpy()
    np.testing.assert_allclose(policy.mean_action(obs), expected, rtol=1e-9, atol=1e-9)
    assert isinstance(root, InertObject)
    np.testing.assert_allclose(policy.log_std.detach().numpy(), root.get("log_std").double().numpy())


@needs_data
def test_imported_relocate_expert_succeeds() -> None:
    task = tasks.load("relocate")
    policy = import_mjrl_policy(POLICIES / "relocate-v0.pickle", obs_dim=39, act_dim=30)
    with ThreadedSampler(task, n_envs=20, n_threads=2) as sampler:
        result = evaluate(policy, task, sampler, 20, seed=0, deterministic=True)
    assert result.success_rate >= 0.95, result


@needs_data
def test_door_demos_load() -> None:
    demos = [d.trajectory for d in read_dapg(DOOR_DEMOS.read_bytes(), "door")]
    assert len(demos) == 25
    assert all(d.obs_dim == 39 and d.act_dim == 28 for d in demos)
    assert set(demos[0].init_state) == {"qpos", "qvel", "door_body_pos"}
    assert max(np.abs(d.actions).max() for d in demos) > 1.0  # human data, not clipped


# ----------------------------------------------------------------------------- CLI
def _last_json(capsys) -> dict:
    out = capsys.readouterr().out.strip().splitlines()
    return json.loads(out[-1])


@needs_data
def test_cli_import_eval_and_export(tmp_path, capsys) -> None:
    out = tmp_path / "relocate.pt"
    assert main(["policies", "import-dapg", str(POLICIES / "relocate-v0.pickle"),
                 "--task", "relocate", "-o", str(out)]) == 0
    assert _last_json(capsys)["policy"] == str(out)
    assert torch.load(out, weights_only=True)["task"] == "relocate"
    assert main(["eval", str(out), "--task", "relocate", "--episodes", "3", "--seed", "1"]) == 0
    result = _last_json(capsys)
    assert result["success_rate"] == pytest.approx(1.0)
    assert main(["policies", "export", str(out), "--torchscript", str(tmp_path / "p.ts")]) == 0
    assert (tmp_path / "p.ts").is_file()
    assert main(["eval", str(out), "--task", "door", "--episodes", "1"]) == 2  # wrong task


@needs_data
def test_cli_train_writes_run_folder_and_resumes(tmp_path, capsys) -> None:
    run = tmp_path / "run"
    args = ["train", "--algo", "dapg", "--task", "door", "--demos-file", str(DOOR_DEMOS),
            "--set", "trajectories=2", "--set", "eval_episodes=1", "--set", "bc_epochs=1",
            "--set", "vf_epochs=1", "--set", "checkpoint_every=1", "--seed", "4",
            "--iterations", "1", "--out", str(run), "--sampler", "serial"]
    assert main(args) == 0
    final = _last_json(capsys)
    assert final["algo"] == "dapg" and "success_rate" in final and final["iteration"] == 1
    assert {"config.json", "metrics.jsonl", "checkpoint.pt", "policy.pt", "policy.ts"} <= {
        p.name for p in run.iterdir()}
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["iteration"] == 1 and state["algo"] == "dapg"
    assert main(["train", "--resume", str(run), "--set", "seed=1"]) == 2  # no overrides
    # `eval` takes the run folder itself: its checkpoint, in its own task.
    assert main(["eval", str(run), "--episodes", "2", "--seed", "7777777", "--envs", "2"]) == 0
    evaluated = _last_json(capsys)
    assert (evaluated["task"], evaluated["algo"], evaluated["checkpoint_iteration"]) == (
        "door", "dapg", 1)
    assert evaluated["episodes"] == 2 and 0.0 <= evaluated["success_rate"] <= 1.0
    assert evaluated["best_at"] == 1 and evaluated["last_success"] == final["success_rate"]
    assert main(["eval", str(run), "--policy-of", "best", "--episodes", "1", "--envs", "1"]) == 0
    best = _last_json(capsys)
    assert (best["policy_of"], best["policy_iteration"]) == ("best", best["best_at"])
    assert main(["eval", str(run), "--task", "pen", "--episodes", "1"]) == 2  # not its task
    capsys.readouterr()
    assert main(["eval", str(tmp_path), "--episodes", "1"]) == 2  # no checkpoint.pt
    assert "without checkpoint.pt" in capsys.readouterr().err
    assert main(["train", "--algo", "dapg", "--task", "door", "--set", "bogus=1",
                 "--demos-file", str(DOOR_DEMOS)]) == 2


@needs_data
def test_cli_demos_generate_stores_expert_demos(tmp_path, capsys) -> None:
    from backend.store import Store

    db = tmp_path / "demos.sqlite"
    assert main(["demos", "generate", "--task", "relocate", "--policy",
                 str(POLICIES / "relocate-v0.pickle"), "--episodes", "2", "--db", str(db)]) == 0
    result = _last_json(capsys)
    assert result["stored"] == 2
    records = Store.open(db).demos.list(task="relocate")
    assert len(records) == 2
    # train reads every stored demo of the task by default, or a selector
    assert main(["train", "--algo", "bc", "--task", "relocate", "--db", str(db),
                 "--demos", "source:policy", "--iterations", "1", "--set", "eval_episodes=1",
                 "--out", str(tmp_path / "run"), "--sampler", "serial"]) == 0
    assert _last_json(capsys)["success_rate"] is not None
    assert main(["train", "--algo", "bc", "--task", "door", "--db", str(db)]) == 2  # no demos


@needs_data
def test_evaluate_both_modes_use_the_same_states() -> None:
    task = tasks.load("door", horizon=30, success_steps=2)
    policy = import_mjrl_policy(POLICIES / "door-v0.pickle", obs_dim=39, act_dim=28)
    with ThreadedSampler(task, n_envs=2, n_threads=2) as sampler:
        both = evaluate_both(policy, task, sampler, 2, seed=5)
        again = evaluate(policy, task, sampler, 2, seed=5)
    assert both["success_rate"] == again.success_rate
    assert {"success_rate_sampled", "return_mean_sampled"} <= set(both)
