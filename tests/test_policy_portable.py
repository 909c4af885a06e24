"""Portable policies: the ONNX, torch.export and TorchScript forms of a policy's mean action,
checked against our own float64 forward pass on real observations (the released DAPG door
policy on the 25 human door demos), in onnxruntime for ONNX; and `dexstudio policies export`.
"""

from __future__ import annotations

import io
import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from backend.cli import main
from backend.learn.export import (
    PORTABLE_FORMATS,
    PolicyFileError,
    convert_policy,
    policy_bytes,
)
from backend.learn.mjrl_import import import_mjrl_policy
from backend.store.formats import read_dapg
from tests.conftest import DOOR_DEMOS, POLICIES, require_shared

# float32 in the exported graph against float64 in ours: the door policy's mean actions reach
# |a| ≈ 1.4, float32 resolves ~1e-7 there, and three layers of 32 units add a few ulps. Measured
# 4.2e-7 (ONNX) and 4.5e-7 (TorchScript, torch.export) over the 6729 observations.
TOLERANCE = 1e-5


@pytest.fixture(scope="module")
def door():
    """(policy, stored policy file bytes, (6729, 39) observations of the human door demos)."""
    policy = import_mjrl_policy(require_shared(POLICIES / "door-v0.pickle"))
    demos = read_dapg(require_shared(DOOR_DEMOS).read_bytes(), "door")
    observations = np.concatenate([d.trajectory.observations for d in demos])
    return policy, policy_bytes(policy, "door", {"source": "dapg-mjrl"}), observations


def run_portable(fmt: str, data: bytes, observations: np.ndarray) -> np.ndarray:
    """Mean actions of `observations` computed by the exported file alone, the way its users
    load it (onnxruntime for ONNX, plain torch for the others)."""
    batch = observations.astype(np.float32)
    if fmt == "onnx":
        session = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
        return session.run(["action"], {"observation": batch})[0]
    if fmt == "torch_export":
        module = torch.export.load(io.BytesIO(data)).module()
    else:
        module = torch.jit.load(io.BytesIO(data))
    return module(torch.from_numpy(batch)).numpy()


@pytest.mark.parametrize("fmt", sorted(PORTABLE_FORMATS))
def test_portable_policy_matches_our_forward_pass_on_real_observations(door, fmt):
    policy, stored, observations = door
    data = convert_policy(stored, fmt)
    expected = policy.mean_action(observations)  # float64, our own forward pass
    actions = run_portable(fmt, data, observations)
    assert actions.shape == (len(observations), 28) and actions.dtype == np.float32
    error = float(np.abs(actions - expected).max())
    print(f"{fmt}: max abs difference {error:.2e} over {len(observations)} observations")
    assert error <= TOLERANCE
    # The batch size is free: one observation gives that row of the batch's result.
    np.testing.assert_allclose(run_portable(fmt, data, observations[7:8]), actions[7:8],
                               rtol=0, atol=1e-6)


def test_onnx_model_is_valid_and_describes_itself(door):
    stored = door[1]
    model = onnx.load_from_string(convert_policy(stored, "onnx"))
    onnx.checker.check_model(model, full_check=True)
    assert model.opset_import[0].version == 20
    [observation], [action] = model.graph.input, model.graph.output
    assert observation.name == "observation" and action.name == "action"
    assert [d.dim_param or d.dim_value for d in observation.type.tensor_type.shape.dim] == ["batch", 39]
    assert [d.dim_param or d.dim_value for d in action.type.tensor_type.shape.dim] == ["batch", 28]
    assert {p.key: p.value for p in model.metadata_props} == {
        "task": "door", "obs_dim": "39", "act_dim": "28"}


def test_unknown_format_is_refused_by_name(door):
    with pytest.raises(PolicyFileError, match=r"'tflite'.*onnx"):
        convert_policy(door[1], "tflite")


def _last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_cli_export_writes_every_portable_format(door, tmp_path, capsys):
    policy, stored, observations = door
    source = tmp_path / "door.pt"
    source.write_bytes(stored)
    files = {"onnx": tmp_path / "door.onnx", "torch_export": tmp_path / "door.pt2",
             "torchscript": tmp_path / "door.ts.pt"}
    assert main(["policies", "export", str(source), "--task", "door", "--onnx", str(files["onnx"]),
                 "--torch-export", str(files["torch_export"]),
                 "--torchscript", str(files["torchscript"])]) == 0
    assert _last_json(capsys) == {fmt: str(path) for fmt, path in files.items()}
    expected = policy.mean_action(observations[:50])
    for fmt, path in files.items():
        actions = run_portable(fmt, path.read_bytes(), observations[:50])
        assert np.abs(actions - expected).max() <= TOLERANCE, fmt

    # Straight from a released mjrl pickle, too.
    assert main(["policies", "export", str(POLICIES / "door-v0.pickle"),
                 "--onnx", str(tmp_path / "mjrl.onnx")]) == 0
    assert np.abs(run_portable("onnx", (tmp_path / "mjrl.onnx").read_bytes(), observations[:50])
                  - expected).max() <= TOLERANCE


def test_cli_export_refuses_a_policy_of_another_task_and_an_empty_request(door, tmp_path, capsys):
    source = tmp_path / "door.pt"
    source.write_bytes(door[1])
    out = tmp_path / "x.onnx"
    assert main(["policies", "export", str(source), "--task", "relocate", "--onnx", str(out)]) == 2
    assert "policy act_dim 28, task needs 30" in capsys.readouterr().err
    assert not out.exists()
    assert main(["policies", "export", str(source)]) == 2
    assert "--onnx FILE" in capsys.readouterr().err


def test_every_portable_format_is_offered_by_rest_and_the_cli():
    """The REST `format` choices and the `policies export` flags are written out (neither may
    import torch to build itself): they must name exactly the formats export.py converts to."""
    from typing import get_args

    from backend.api.routes.runs import PolicyFormat
    from backend.commands.policies import EXPORT_FLAGS

    literal, _query = get_args(PolicyFormat)
    assert set(get_args(literal)) == {"state_dict", *PORTABLE_FORMATS}
    assert set(EXPORT_FLAGS) == set(PORTABLE_FORMATS)
