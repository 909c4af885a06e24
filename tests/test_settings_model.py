"""The one settings mechanism (backend/core/settings_model.py) across every settings class: the
JSON schema the API serves and the pages read, errors that name the field and the value (from
Python, the CLI and REST), and configs stored by earlier versions loading unchanged."""

from __future__ import annotations

import json
import pickle

import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.cli import main
from backend.core.config import Settings
from backend.core.settings_model import ConfigError, SettingsModel
from backend.learn.configs import (
    CONFIG_CLASSES,
    AIRLConfig,
    BCConfig,
    DAPGConfig,
    NPGConfig,
    make_config,
)
from backend.retarget.ik import IKConfig
from backend.retarget.keypoints import BoneLimits
from backend.retarget.pso import PSOConfig
from backend.retarget.retargeter import FilterConfig, PoseFilterConfig, RetargetConfig
from backend.sim.tasks import TaskConfig, default_config, load, task_names
from backend.studio.settings import SessionSettings, SettingsError

SETTINGS_CLASSES = (*CONFIG_CLASSES.values(), TaskConfig, PSOConfig, RetargetConfig, FilterConfig,
                    PoseFilterConfig, IKConfig, BoneLimits, SessionSettings)


def _example(cls: type[SettingsModel]) -> SettingsModel:
    return cls(name="door") if cls is TaskConfig else cls()


# ====================================================================== schema
def _check_property(where: str, prop: dict, required: bool) -> None:
    assert prop.get("description"), f"{where}: no description"
    assert "type" in prop, f"{where}: no type"
    assert required or "default" in prop, f"{where}: no default"
    kind = prop["type"]
    kind = next(t for t in kind if t != "null") if isinstance(kind, list) else kind
    if kind in ("integer", "number"):
        assert "minimum" in prop or "exclusiveMinimum" in prop, f"{where}: no minimum"
        assert "maximum" in prop or "exclusiveMaximum" in prop, f"{where}: no maximum"
    elif kind == "string":
        assert prop.get("enum") or "maxLength" in prop, f"{where}: neither enum nor maxLength"
    elif kind == "array":
        items = prop.get("prefixItems") or [prop["items"]]
        for i, item in enumerate(items):
            assert "minimum" in item and "maximum" in item, f"{where}[{i}]: unbounded items"
        assert prop.get("minItems", 0) >= 1, f"{where}: may be empty"
    elif kind == "object" and "properties" in prop:  # nested settings
        for name, nested in prop["properties"].items():
            _check_property(f"{where}.{name}", nested, name in prop.get("required", ()))
    else:
        assert kind in ("boolean", "object"), f"{where}: unexpected type {kind}"


@pytest.mark.parametrize("cls", SETTINGS_CLASSES, ids=lambda c: c.__name__)
def test_schema_has_type_default_description_and_range_or_choices(cls) -> None:
    schema = cls.json_schema()
    json.dumps(schema)  # what the API serves
    assert schema["title"] == cls.__name__ and schema["description"]
    assert schema["additionalProperties"] is False
    assert set(schema["properties"]) == set(cls.model_fields) == set(cls.field_docs())
    for name, prop in schema["properties"].items():
        _check_property(f"{cls.__name__}.{name}", prop, name in schema.get("required", ()))
    example = _example(cls)
    assert cls.from_dict(example.to_dict()) == example
    assert pickle.loads(pickle.dumps(example)) == example  # the Ray path pickles configs
    with pytest.raises(ValueError):  # frozen
        example.seed = 3  # type: ignore[misc]


def test_schema_defaults_are_the_defaults_and_docs_the_docstrings() -> None:
    for cls in SETTINGS_CLASSES:
        defaults = _example(cls).to_dict()
        props = cls.json_schema()["properties"]
        for name, prop in props.items():
            if "default" in prop:
                assert prop["default"] == defaults[name], (cls.__name__, name)
            assert prop["description"] == cls.field_docs()[name]
    pen = TaskConfig.json_schema()["properties"]
    assert pen["name"]["enum"] == list(task_names()) and pen["reward_type"]["enum"] == ["dense", "sparse"]
    assert (pen["horizon"]["minimum"], pen["horizon"]["maximum"]) == (1, 10_000)
    pso = PSOConfig.json_schema()["properties"]
    assert (pso["n_particles"]["minimum"], pso["n_particles"]["maximum"]) == (2, 256)
    assert pso["seed"]["type"] == ["integer", "null"]
    assert RetargetConfig.json_schema()["properties"]["joint_filter"]["default"]["beta"] == 0.5


def test_the_settings_route_serves_the_task_and_pso_schemas(tmp_path) -> None:
    with TestClient(create_app(Settings(db=tmp_path / "s.sqlite", auth=False, workers=0))) as client:
        body = client.get("/api/settings").json()
    assert body["task"] == TaskConfig.json_schema() and body["pso"] == PSOConfig.json_schema()
    from backend.studio.settings import SessionSettings

    assert body["session"] == SessionSettings.json_schema()
    assert body["session"]["properties"]["task"]["enum"] == list(task_names())
    assert body["task_defaults"] == {name: default_config(name).to_dict() for name in task_names()}
    assert body["task_defaults"]["pen"]["horizon"] == 100


# ====================================================================== errors name field and value
@pytest.mark.parametrize(("make", "field", "text"), [
    (lambda: DAPGConfig(iterations=0), "iterations", "DAPGConfig.iterations must be in [1, 100000], got 0"),
    (lambda: NPGConfig.from_dict({"gamma": 1.5}), "gamma", "NPGConfig.gamma must be in [0.0, 1.0], got 1.5"),
    (lambda: BCConfig(epochs="5"), "epochs", "BCConfig.epochs must be an integer, got '5'"),
    (lambda: BCConfig(log_std_from_data=1), "log_std_from_data", "must be true or false, got 1"),
    (lambda: BCConfig(lr=float("nan")), "lr", "BCConfig.lr must be finite, got nan"),
    (lambda: AIRLConfig(reward_source="x"), "reward_source", "must be one of g, f, logit, got 'x'"),
    (lambda: DAPGConfig(policy_hidden=[32, 0]), "policy_hidden", "policy_hidden[1] must be in [1, 4096], got 0"),
    (lambda: DAPGConfig(min_log_std=1.0), "min_log_std", "must not exceed init_log_std (0.0)"),
    (lambda: DAPGConfig.from_dict({"stepsize": 1}), "stepsize", "unknown DAPGConfig setting(s): 'stepsize'"),
    (lambda: make_config("npg").replace(cg_iters=0), "cg_iters", "NPGConfig.cg_iters must be in [1, 1000], got 0"),
    (lambda: load("door", horizon=0), "horizon", "TaskConfig.horizon must be in [1, 10000], got 0"),
    (lambda: TaskConfig(name="juggle"), "name", "must be one of relocate, door, hammer, pen, got 'juggle'"),
    (lambda: PSOConfig(n_particles=10**9), "n_particles", "PSOConfig.n_particles must be in [2, 256], got 1000000000"),
    (lambda: PSOConfig(grasp_ramp_m=(0.1,)), "grasp_ramp_m", "must have at least 2 item(s)"),
    (lambda: PSOConfig(grasp_ramp_m=(0.03, 0.06)), "grasp_ramp_m", "start > full"),
    (lambda: RetargetConfig(pso={"c1": -1.0}), "pso.c1", "PSOConfig.c1 must be in [0.0, 5.0], got -1.0"),
    (lambda: BoneLimits(min_m=0.05, max_m=0.01), "min_m", "must be below max_m"),
    (lambda: SessionSettings(pso={"iterations": 0}), "pso.iterations", "PSOConfig.iterations must be in [1, 100], got 0"),
    (lambda: SessionSettings(demonstrator=""), "demonstrator", "must be at least 1 character(s) long, got ''"),
])
def test_python_errors_name_the_field_and_the_value(make, field, text) -> None:
    with pytest.raises(ConfigError) as caught:
        make()
    assert caught.value.field == field
    assert text in str(caught.value)
    copy = pickle.loads(pickle.dumps(caught.value))  # e.g. from a Ray worker
    assert (type(copy), copy.field, str(copy)) == (type(caught.value), field, str(caught.value))


def test_a_studio_setting_error_is_the_studios_own_error() -> None:
    with pytest.raises(SettingsError) as caught:
        SessionSettings().replace(control_rate_hz=0.0)
    assert caught.value.field == "control_rate_hz" and "got 0.0" in str(caught.value)


def test_overrides_parse_by_the_fields_json_types() -> None:
    assert DAPGConfig.parse_overrides(["policy_hidden=64,64", "bc_transforms=off", "lambda0=1e-2",
                                       "demo_weight_form=max_advantage"]) == {
        "policy_hidden": (64, 64), "bc_transforms": False, "lambda0": 0.01,
        "demo_weight_form": "max_advantage"}
    assert AIRLConfig.parse_overrides(["disc_hidden=[16, 16]", "mask_start=null"]) == {
        "disc_hidden": (16, 16), "mask_start": None}
    assert AIRLConfig.parse_overrides(["policy_hidden=32x32"])["policy_hidden"] == (32, 32)
    with pytest.raises(ConfigError, match=r"AIRLConfig\.state_masking: cannot read 'maybe'") as caught:
        AIRLConfig.parse_overrides(["state_masking=maybe"])
    assert caught.value.field == "state_masking"


def test_cli_refuses_a_bad_value_naming_field_and_value(tmp_path, capsys) -> None:
    db = str(tmp_path / "cli.sqlite")
    assert main(["train", "--db", db, "--algo", "dapg", "--task", "door",
                 "--set", "iterations=0"]) == 2
    assert "DAPGConfig.iterations must be in [1, 100000], got 0" in capsys.readouterr().err
    assert main(["train", "--db", db, "--algo", "bc", "--task", "door",
                 "--set", "policy_hidden=64,0"]) == 2
    assert "BCConfig.policy_hidden[1] must be in [1, 4096], got 0" in capsys.readouterr().err
    assert main(["demonstrate", "--db", db, "--episodes", "1",
                 "--target-rate-cutoff-hz", "-1"]) == 2
    assert "RetargetConfig.target_rate_cutoff_hz must be in [0.0, 1000.0], got -1.0" in (
        capsys.readouterr().err)


def test_rest_refuses_a_bad_value_with_a_422_naming_field_and_value(tmp_path) -> None:
    with TestClient(create_app(Settings(db=tmp_path / "r.sqlite", auth=False, workers=0))) as client:
        cases = [({"config": {"iterations": 0}}, ["body", "config", "iterations"],
                  "NPGConfig.iterations must be in [1, 100000], got 0"),
                 ({"config": {"policy_hidden": [8, 99999]}}, ["body", "config", "policy_hidden"],
                  "NPGConfig.policy_hidden[1] must be in [1, 4096], got 99999"),
                 ({"config": {"gamma": "high"}}, ["body", "config", "gamma"],
                  "NPGConfig.gamma must be a number, got 'high'"),
                 ({"task_overrides": {"success_steps": -1}}, ["body", "task_overrides"],
                  "TaskConfig.success_steps must be in [0, 10000], got -1")]
        for extra, loc, message in cases:
            response = client.post("/api/runs", json={"algo": "npg", "task": "door", **extra})
            assert response.status_code == 422, response.text
            [detail] = response.json()["detail"]
            assert detail["loc"] == loc and message in detail["msg"], detail
        assert client.get("/api/runs").json()["count"] == 0


# ====================================================================== stored configs
# Exactly what the dataclass configs of the previous version wrote into runs.config (to_dict,
# JSON: tuples as lists) and into demos.pso_settings (dataclasses.asdict, JSON).
OLD_AIRL_ROW = (
    '{"seed": 0, "policy_hidden": [32, 32], "init_log_std": 0.0, "min_log_std": -3.0, '
    '"eval_episodes": 25, "eval_seed": 1000000, "checkpoint_every": 5, "iterations": 100, '
    '"trajectories": 200, "step_size": 0.1, "cg_iters": 10, "damping": 0.0001, "gamma": 0.995, '
    '"gae_lambda": 0.97, "vf_hidden": [128, 128], "vf_epochs": 2, "vf_batch_size": 64, '
    '"vf_lr": 0.001, "vf_weight_decay": 0.001, "bc_epochs": 5, "bc_lr": 0.001, '
    '"bc_batch_size": 32, "bc_transforms": true, "lambda0": 0.01, "lambda1": 0.95, '
    '"demo_weight_form": "constant", "disc_hidden": [64, 64], "disc_lr": 0.001, '
    '"disc_batch_size": 256, "disc_steps": 10, "disc_min_loss": 0.01, "disc_warmup_steps": 300, '
    '"disc_input_norm": true, "generator_updates_max": 4, "generator_ramp_iterations": 150, '
    '"reward_source": "g", "state_masking": true, "mask_start": null, "normalise_reward": false, '
    '"norm_beta": 0.005, "augment": false, "augment_angle_deg": 25.0, "augment_copies": 5, '
    '"noise_samples": false, "noise_fraction": 0.2, "noise_std": 1.0, '
    '"exploration_temperature": 0.0, "temperature_decay": 0.95}')
OLD_PSO_SETTINGS = (
    '{"n_particles": 16, "iterations": 5, "w": 0.7298, "c1": 2.044, "c2": 0.949, "ftol": 5e-05, '
    '"ftol_iter": 1, "activation_distance": 0.075, "radius_base_m": 0.0, "radius_base_rad": 0.0, '
    '"radius_wrist_rad": 0.0, "radius_finger_rad": 0.3, "grasp_ramp_m": [0.06, 0.035], '
    '"init_spread": 0.3, "synergy_range": [-0.2, 0.8], "velocity_clamp": 0.5, "w_pose": 0.15, '
    '"w_smooth": 1.0, "w_task": 1.0, "w_gap": 1.0, "w_contact": 1.0, "w_force": 1.0, '
    '"w_slip": 0.25, "slip_speed_weight": 1.0, "gap_of": "state", "squeeze_depth_m": 0.01, '
    '"grip_force_n": 12.0, "threads": 2, "seed": null}')


def test_configs_stored_by_the_previous_version_load_unchanged(store) -> None:
    from backend.store import RunSpec

    old = json.loads(OLD_AIRL_ROW)
    cfg = AIRLConfig.from_dict(old)
    assert cfg == AIRLConfig(state_masking=True) and cfg.disc_hidden == (64, 64)
    # Written back the same, plus the fields added since at the defaults that reproduce how
    # the row trained (the switches for recordings are off).
    added = {"disc_policy_term": "log_pi", "disc_grad_penalty": 0.0, "progress_ranking": 0.0,
             "progress_min_gap": 10}
    assert cfg.to_dict() == {**old, **added}
    # A row from before a field existed takes its default; a JSON float for an integer loads.
    older = {k: v for k, v in old.items() if k not in ("disc_input_norm", "disc_warmup_steps")}
    assert make_config("airl", {**older, "iterations": 100.0}) == cfg.replace(
        disc_input_norm=True, disc_warmup_steps=300)
    assert PSOConfig.from_dict(json.loads(OLD_PSO_SETTINGS)) == PSOConfig()
    # (control came later: a run stored before it trains in the position MDP, as it did)
    assert load("pen", **{"horizon": 50}).config.to_dict() == {
        "name": "pen", "horizon": 50, "frame_skip": 5, "success_steps": 20, "reward_type": "dense",
        "control": "position"}
    # Through the store, the way a worker reads a queued run.
    [run_id] = store.runs.create_many([RunSpec(algo="airl", task="relocate", config=old, seed=0,
                                               demo_ids=[], iterations=100, group_id="old",
                                               task_overrides={"horizon": 30})])
    record = store.runs.get(run_id)
    assert make_config(record.algo, record.config) == cfg
    assert load(record.task, **record.task_overrides).config.horizon == 30
