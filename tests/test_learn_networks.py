"""Policy networks, the batch-invariant snapshot, policy files (state dict, TorchScript) and the
config classes (validation, (de)serialisation, JSON schema, presets)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from backend.learn import configs
from backend.learn.configs import (
    AIRLConfig,
    BCConfig,
    ConfigError,
    DAPGConfig,
    GAILConfig,
    NPGConfig,
    make_config,
    preset,
)
from backend.learn.export import (
    PolicyFileError,
    export_torchscript,
    load_any_policy,
    load_policy,
    save_policy,
)
from backend.learn.networks import GaussianMLPPolicy
from backend.sim import tasks
from backend.sim.sampler import SerialSampler, ThreadedSampler


def _policy(seed: int = 0) -> GaussianMLPPolicy:
    rng = np.random.default_rng(seed)
    policy = GaussianMLPPolicy(39, 30, seed=seed, init_log_std=-0.5)
    policy.set_normalisation(rng.normal(size=39), rng.uniform(0.5, 2, 39),
                             rng.normal(size=30) * 0.1, rng.uniform(0.5, 1, 30))
    with torch.no_grad():
        policy.layers[-1].weight.mul_(50)
    return policy


# ----------------------------------------------------------------------------- networks
def test_snapshot_is_batch_invariant_and_matches_torch() -> None:
    policy = _policy()
    snap = policy.snapshot()
    obs = np.random.default_rng(1).normal(size=(37, 39))
    noise = np.random.default_rng(2).normal(size=(37, 30))
    full = snap(obs, noise)
    for b in (1, 5, 16):
        for start in (0, 3, 20):  # rows at other offsets (and so other memory alignments) too
            rows = slice(start, start + b)
            np.testing.assert_array_equal(snap(obs[rows], noise[rows]), full[rows])  # bitwise
    np.testing.assert_allclose(snap(obs, None), policy.mean_action(obs), rtol=1e-12, atol=1e-12)
    std = np.exp(policy.log_std.detach().numpy())
    np.testing.assert_allclose(full, snap(obs, None) + std * noise, rtol=1e-12)


def test_log_prob_entropy_and_floor() -> None:
    policy = _policy()
    obs = torch.randn(4, 39, dtype=torch.float64)
    act = torch.randn(4, 30, dtype=torch.float64)
    dist = torch.distributions.Normal(policy(obs), torch.exp(policy.log_std))
    torch.testing.assert_close(policy.log_prob(obs, act), dist.log_prob(act).sum(-1))
    torch.testing.assert_close(policy.entropy(), dist.entropy()[0].sum())
    flat = policy.flat_parameters()
    flat[-30:] = -10.0
    policy.set_flat_parameters(flat)
    assert float(policy.log_std.detach().min()) == pytest.approx(policy.min_log_std)


def test_serial_and_threaded_samplers_agree_bitwise() -> None:
    task = tasks.load("relocate", horizon=8, success_steps=2)
    snap = _policy().snapshot()
    serial = SerialSampler(task).sample(snap, 5, seed=11)
    with ThreadedSampler(task, n_envs=3, n_threads=2) as threaded_sampler:
        threaded = threaded_sampler.sample(snap, 5, seed=11)
    for a, b in zip(serial, threaded, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.observations, b.observations)


# ----------------------------------------------------------------------------- files
def test_policy_state_dict_file_round_trip(tmp_path) -> None:
    policy = _policy()
    path = save_policy(policy, tmp_path / "p.pt", task="relocate", metadata={"algo": "dapg"})
    raw = torch.load(path, weights_only=True)  # plain torch, no DexStudio classes needed
    assert raw["format"] == "dexstudio-policy" and raw["architecture"]["hidden"] == [32, 32]
    loaded, info = load_policy(path)
    assert info["task"] == "relocate" and info["metadata"]["algo"] == "dapg"
    obs = np.random.default_rng(3).normal(size=(6, 39))
    np.testing.assert_array_equal(loaded.mean_action(obs), policy.mean_action(obs))
    np.testing.assert_array_equal(load_any_policy(path, obs_dim=39).mean_action(obs),
                                  policy.mean_action(obs))
    with pytest.raises(PolicyFileError, match="act_dim"):
        load_any_policy(path, act_dim=28)
    bad = tmp_path / "bad.pt"
    torch.save({"x": 1}, bad)
    with pytest.raises(PolicyFileError, match="format"):
        load_policy(bad)


@pytest.mark.server
def test_torchscript_export_loads_without_dexstudio(tmp_path) -> None:
    policy = _policy()
    path = export_torchscript(policy, tmp_path / "p.ts")
    obs = np.random.default_rng(4).normal(size=(3, 39))
    code = (
        "import json, sys, torch\n"
        f"m = torch.jit.load({str(path)!r})\n"
        f"out = m(torch.tensor({obs.tolist()!r}))\n"
        "assert not any(k == 'backend' or k.startswith('backend.') for k in sys.modules)\n"
        "print(json.dumps(out.tolist()))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True, cwd=tmp_path, timeout=120)
    out = np.array(json.loads(proc.stdout.strip().splitlines()[-1]))
    np.testing.assert_allclose(out, policy.mean_action(obs), rtol=1e-4, atol=1e-4)


# ----------------------------------------------------------------------------- configs
ALL_CONFIGS = (BCConfig, NPGConfig, DAPGConfig, AIRLConfig, GAILConfig)


@pytest.mark.parametrize("cls", ALL_CONFIGS, ids=lambda c: c.__name__)
def test_every_field_has_a_docstring_and_schema_entry(cls) -> None:
    docs = cls.field_docs()
    names = list(cls.model_fields)
    assert set(docs) == set(names)
    assert all(docs[n] for n in names), [n for n in names if not docs[n]]
    schema = cls.json_schema()
    assert schema["x-algo"] == cls.ALGO and schema["additionalProperties"] is False
    for name in names:
        prop = schema["properties"][name]
        assert {"type", "default", "description"} <= set(prop)
    json.dumps(schema)  # JSON-serialisable
    assert cls.from_dict(cls().to_dict()) == cls()


def test_schema_carries_ranges_and_choices() -> None:
    props = DAPGConfig.json_schema()["properties"]
    assert props["step_size"]["minimum"] == 1e-6 and props["step_size"]["default"] == 0.05
    assert NPGConfig.json_schema()["properties"]["step_size"]["default"] == 0.1
    assert AIRLConfig().step_size == 0.1 and DAPGConfig().demo_weight_form == "constant"
    assert props["demo_weight_form"]["enum"] == ["max_advantage", "constant"]
    assert props["policy_hidden"]["type"] == "array"
    assert AIRLConfig.json_schema()["properties"]["mask_start"]["type"] == ["integer", "null"]


def test_validation_names_field_and_value() -> None:
    with pytest.raises(ValueError, match=r"NPGConfig\.gamma .*1\.5"):
        NPGConfig(gamma=1.5)
    with pytest.raises(ValueError, match=r"AIRLConfig\.reward_source .*'x'"):
        AIRLConfig(reward_source="x")
    with pytest.raises(ValueError, match=r"BCConfig\.epochs must be an integer"):
        BCConfig(epochs="5")
    with pytest.raises(ValueError, match=r"policy_hidden"):
        DAPGConfig(policy_hidden=(32, 0))
    with pytest.raises(ConfigError, match=r"'bogus'"):
        DAPGConfig.from_dict({"bogus": 1, "seed": 2})
    with pytest.raises(ConfigError, match="unknown"):
        DAPGConfig.parse_overrides(["nope=1"])
    cfg = AIRLConfig.from_dict({"policy_hidden": [64, 64], "iterations": 3.0})
    assert cfg.policy_hidden == (64, 64) and cfg.iterations == 3


def test_parse_overrides_types() -> None:
    values = AIRLConfig.parse_overrides(["state_masking=true", "disc_hidden=32,32",
                                         "mask_start=none", "step_size=0.05", "iterations=7"])
    assert values == {"state_masking": True, "disc_hidden": (32, 32), "mask_start": None,
                      "step_size": 0.05, "iterations": 7}
    with pytest.raises(ConfigError, match="cannot read"):
        AIRLConfig.parse_overrides(["iterations=many"])


def test_presets() -> None:
    expected = {"BC", "DAPG", "AIRL vanilla", "AIRL + masking", "AIRL + normalisation",
                "AIRL + augmentation", "AIRL + noise samples", "GAIL"}
    assert expected <= set(configs.PRESETS)
    for name in configs.PRESETS:
        algo, cfg = preset(name)
        assert algo == cfg.ALGO
    assert preset("AIRL + masking")[1].state_masking is True
    assert preset("AIRL + normalisation")[1].normalise_reward is True
    assert preset("AIRL + normalisation")[1].norm_beta == 0.005
    assert preset("AIRL vanilla")[1] == AIRLConfig()
    assert make_config("gail").lambda0 == 0.0
    with pytest.raises(ConfigError):
        preset("AIRL deluxe")
