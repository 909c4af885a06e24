"""Policy files: our `.pt` (state dict + architecture, readable by plain
`torch.load(weights_only=True)`) and the portable forms of its mean action (normalisation
included), each loadable without DexStudio: TorchScript (`torch.jit.load`; torch now warns that
TorchScript is deprecated), ONNX (onnxruntime or any ONNX runtime, no torch needed) and
torch.export (`torch.export.load`).

Must not import FastAPI or the store.
"""

from __future__ import annotations

import io
import logging
import os
import pickle
import tempfile
import threading
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from backend.learn.mjrl_import import import_mjrl_policy
from backend.learn.networks import GaussianMLPPolicy, policy_from_architecture

POLICY_FORMAT = "dexstudio-policy"
POLICY_VERSION = 1


class PolicyFileError(ValueError):
    """A file that is not a DexStudio policy (or one of another version)."""


def policy_to_dict(policy: GaussianMLPPolicy, *, task: str | None = None,
                   metadata: dict[str, Any] | None = None) -> dict[str, Any]:
    """The policy as a plain dict: format, version, task, architecture, state_dict, metadata."""
    return {"format": POLICY_FORMAT, "version": POLICY_VERSION, "task": task,
            "architecture": policy.architecture(),
            "state_dict": {k: v.detach().clone() for k, v in policy.state_dict().items()},
            "metadata": dict(metadata or {})}


#: Bounds on what a policy file may declare, checked before any network is built: a file
#: of a few bytes must not make the reader allocate gigabytes (hidden sizes of 12,000).
MAX_POLICY_WIDTH = 4096  # the config's bound on a hidden layer (configs.LayerSizes)
MAX_POLICY_LAYERS = 16
MAX_POLICY_IO = 10_000  # observation / action sizes (tasks: at most 63 / 30)


def _declared_size(architecture: dict[str, Any], key: str, top: int) -> int:
    value = architecture.get(key)
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= top:
        raise PolicyFileError(f"policy architecture {key} must be an integer in [1, {top}], "
                              f"got {_short(value)}")
    return value


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "…"


def check_policy_dict(data: Any, *, obs_dim: int | None = None, act_dim: int | None = None,
                      needed_by: str = "the task") -> None:
    """Raise PolicyFileError unless `data` is a policy dict (`policy_to_dict`) whose declared
    architecture is within bounds, matches its state dict's tensor shapes exactly and, where
    given, maps obs_dim → act_dim. Nothing is allocated here: the tensors are the file's own,
    so a network built after this check is no larger than the file."""
    if not isinstance(data, dict) or data.get("format") != POLICY_FORMAT:
        raise PolicyFileError("not a DexStudio policy file (no 'format': 'dexstudio-policy' "
                              "marker; a file from GET /api/runs/{id}/policy or "
                              "`dexstudio train` has one)")
    if data.get("version") != POLICY_VERSION:
        raise PolicyFileError(f"unsupported policy file version {_short(data.get('version'))}; "
                              f"this DexStudio reads version {POLICY_VERSION}")
    arch = data.get("architecture")
    if not isinstance(arch, dict):
        raise PolicyFileError(f"policy architecture must be a dict, got {_short(arch)}")
    n_in = _declared_size(arch, "obs_dim", MAX_POLICY_IO)
    n_out = _declared_size(arch, "act_dim", MAX_POLICY_IO)
    hidden = arch.get("hidden")
    if (not isinstance(hidden, list | tuple) or not 1 <= len(hidden) <= MAX_POLICY_LAYERS
            or any(isinstance(h, bool) or not isinstance(h, int) or not 1 <= h <= MAX_POLICY_WIDTH
                   for h in hidden)):
        raise PolicyFileError(f"policy architecture hidden must be 1-{MAX_POLICY_LAYERS} "
                              f"integers in [1, {MAX_POLICY_WIDTH}], got {_short(hidden)}")
    if (obs_dim, act_dim) != (None, None) and (n_in, n_out) != (obs_dim, act_dim):
        raise PolicyFileError(f"the policy maps {n_in} → {n_out}; {needed_by} needs "
                              f"{obs_dim} → {act_dim}")
    sizes = (n_in, *hidden, n_out)
    expected: dict[str, tuple[int, ...]] = {}
    for i in range(len(sizes) - 1):
        expected[f"layers.{i}.weight"] = (sizes[i + 1], sizes[i])
        expected[f"layers.{i}.bias"] = (sizes[i + 1],)
    expected.update({"log_std": (n_out,), "in_shift": (n_in,), "in_scale": (n_in,),
                     "out_shift": (n_out,), "out_scale": (n_out,)})
    state = data.get("state_dict")
    if not isinstance(state, dict):
        raise PolicyFileError(f"policy state_dict must be a dict of tensors, got {_short(state)}")
    if set(state) != set(expected):
        missing, extra = sorted(set(expected) - set(state)), sorted(map(str, set(state) - set(expected)))
        raise PolicyFileError(f"policy state_dict does not fit its architecture: missing "
                              f"{_short(missing)}, unexpected {_short(extra)}")
    for key, shape in expected.items():
        tensor = state[key]
        if not isinstance(tensor, torch.Tensor) or tuple(tensor.shape) != shape:
            got = tuple(tensor.shape) if isinstance(tensor, torch.Tensor) else type(tensor).__name__
            raise PolicyFileError(f"policy state_dict[{key!r}] is {got}; its architecture "
                                  f"declares {shape}")


def policy_from_dict(data: dict[str, Any], *, obs_dim: int | None = None,
                     act_dim: int | None = None, needed_by: str = "the task") -> GaussianMLPPolicy:
    """Inverse of policy_to_dict, after `check_policy_dict` (obs_dim/act_dim: what the caller
    needs, checked before anything is built)."""
    check_policy_dict(data, obs_dim=obs_dim, act_dim=act_dim, needed_by=needed_by)
    try:
        policy = policy_from_architecture(data["architecture"])
        policy.load_state_dict(data["state_dict"])
    except (ValueError, RuntimeError) as exc:
        raise PolicyFileError(f"not a loadable policy: {exc}") from exc
    return policy


def read_policy_file(data: bytes | str | Path, *, source: str = "the file") -> dict[str, Any]:
    """`torch.load(weights_only=True)` of a policy file's bytes (or path), with torch's
    errors turned into PolicyFileError saying what the file is. Nothing in it is executed;
    torch's own message would suggest weights_only=False, which we never do."""
    handle: Any = io.BytesIO(data) if isinstance(data, bytes) else Path(data)
    try:
        return torch.load(handle, weights_only=True)
    except pickle.UnpicklingError as exc:
        refused = next((line.strip() for line in str(exc).splitlines() if "GLOBAL" in line),
                       "it holds objects other than tensors and plain data")
        raise PolicyFileError(f"{source} was refused: it is not a DexStudio policy file, it "
                              f"holds Python objects that a policy file does not ({refused}); "
                              "nothing from it was executed") from exc
    except Exception as exc:  # arbitrary bytes fail in torch.load in many ways (struct, EOF, zip)
        kind = ("a zip archive, but not a torch.save file" if isinstance(data, bytes)
                and data[:2] == b"PK" else "not a torch.save file")
        raise PolicyFileError(f"{source} is not a DexStudio policy file ({kind}: "
                              f"{type(exc).__name__})") from exc


def policy_bytes(policy: GaussianMLPPolicy, task_name: str, meta: dict[str, Any]) -> bytes:
    """The bytes of a policy file (`policy_to_dict`, `torch.save`d): what a run stores."""
    buffer = io.BytesIO()
    torch.save(policy_to_dict(policy, task=task_name, metadata=meta), buffer)
    return buffer.getvalue()


def policy_from_bytes(data: bytes) -> GaussianMLPPolicy:
    """The policy in the bytes of a stored policy file (what a run stores, `policy_bytes`)."""
    return policy_from_dict(read_policy_file(data))


def policy_to_torchscript(data: bytes) -> bytes:
    """TorchScript bytes (mean action incl. normalisation) of a stored policy file."""
    return convert_policy(data, "torchscript")


def torchscript_bytes(policy: GaussianMLPPolicy, *, task: str | None = None) -> bytes:
    """TorchScript of the policy's mean action: (B, obs_dim) float tensor → (B, act_dim)
    float32. (`task` is not recorded: the signature is shared by PORTABLE_FORMATS.)"""
    scripted = torch.jit.script(MeanActionModule(policy).eval())
    buffer = io.BytesIO()
    torch.jit.save(scripted, buffer)
    return buffer.getvalue()


# torch.export traces through dynamo, whose state is process-global: two API threads exporting
# at once must not interleave. A warm export takes about 1 s, the first one in a process ~5 s.
_EXPORT_LOCK = threading.Lock()
ONNX_OPSET = 20
ONNX_INPUT, ONNX_OUTPUT = "observation", "action"


def _traceable(policy: GaussianMLPPolicy) -> dict[str, Any]:
    """What both exporters trace: the mean-action module, an example batch (2 rows, not 1: a
    size-1 dimension would be specialised) and a free batch dimension."""
    return {"mod": MeanActionModule(policy).eval(), "args": (torch.zeros(2, policy.obs_dim),),
            "dynamic_shapes": ({0: torch.export.Dim("batch")},)}


def _quiet_export(build: Callable[[], bytes]) -> bytes:
    """Run an export under the lock, without torch's internal warnings (deprecations inside
    torch.export and 'torchvision is not installed' from the ONNX op registry: nothing a user
    of the file can act on, and they would land in every CLI run's output)."""
    with _EXPORT_LOCK, warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        registry = logging.getLogger("torch.onnx._internal.exporter._registration")
        level = registry.level
        registry.setLevel(logging.ERROR)
        try:
            return build()
        finally:
            registry.setLevel(level)


def onnx_bytes(policy: GaussianMLPPolicy, *, task: str | None = None) -> bytes:
    """ONNX model (opset 20) of the policy's mean action: input `observation` (batch, obs_dim)
    float32 → output `action` (batch, act_dim) float32, the batch size free. The model's
    metadata holds the task, obs_dim and act_dim."""

    def build() -> bytes:
        traced = _traceable(policy)
        program = torch.onnx.export(
            traced["mod"], traced["args"], dynamic_shapes=traced["dynamic_shapes"], dynamo=True,
            input_names=[ONNX_INPUT], output_names=[ONNX_OUTPUT], opset_version=ONNX_OPSET,
            verbose=False)
        model = program.model_proto
        for key, value in (("task", task or ""), ("obs_dim", str(policy.obs_dim)),
                           ("act_dim", str(policy.act_dim))):
            entry = model.metadata_props.add()
            entry.key, entry.value = key, value
        return model.SerializeToString()

    return _quiet_export(build)


def torch_export_bytes(policy: GaussianMLPPolicy, *, task: str | None = None) -> bytes:
    """`torch.export.save`d program of the policy's mean action (the successor torch names for
    TorchScript): `torch.export.load(f).module()(observations)`, the batch size free."""

    def build() -> bytes:
        buffer = io.BytesIO()
        torch.export.save(torch.export.export(**_traceable(policy)), buffer)
        return buffer.getvalue()

    return _quiet_export(build)


#: Portable forms of a policy's mean action: format → (converter, file suffix).
PORTABLE_FORMATS: dict[str, tuple[Callable[..., bytes], str]] = {
    "torchscript": (torchscript_bytes, ".ts.pt"),
    "onnx": (onnx_bytes, ".onnx"),
    "torch_export": (torch_export_bytes, ".pt2"),
}


def _converter(fmt: str) -> Callable[..., bytes]:
    if fmt not in PORTABLE_FORMATS:
        raise PolicyFileError(f"unknown policy format {fmt!r}; expected one of "
                              f"{', '.join(PORTABLE_FORMATS)}")
    return PORTABLE_FORMATS[fmt][0]


def convert_policy(data: bytes, fmt: str) -> bytes:
    """A stored policy file (`policy_bytes`) in one of PORTABLE_FORMATS."""
    convert = _converter(fmt)
    stored = read_policy_file(data)
    return convert(policy_from_dict(stored), task=stored.get("task"))


def export_policy(policy: GaussianMLPPolicy, path: str | Path, fmt: str, *,
                  task: str | None = None) -> Path:
    """Write the policy's mean action in one of PORTABLE_FORMATS (atomically); returns the path."""
    data = _converter(fmt)(policy, task=task)
    path = Path(path)
    _atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))
    return path


def _atomic_write(path: Path, write: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def save_policy(policy: GaussianMLPPolicy, path: str | Path, *, task: str | None = None,
                metadata: dict[str, Any] | None = None) -> Path:
    """Write the policy `.pt` (atomically); returns the path."""
    path = Path(path)
    data = policy_to_dict(policy, task=task, metadata=metadata)
    _atomic_write(path, lambda tmp: torch.save(data, tmp))
    return path


def load_policy(path: str | Path) -> tuple[GaussianMLPPolicy, dict[str, Any]]:
    """(policy, info) from a `.pt` written by save_policy; info has task and metadata."""
    data = read_policy_file(Path(path), source=str(path))
    try:
        policy = policy_from_dict(data)
    except PolicyFileError as exc:
        raise PolicyFileError(f"{path}: {exc}") from exc
    return policy, {"task": data.get("task"), "metadata": data.get("metadata", {}),
                    "architecture": data["architecture"]}


class MeanActionModule(nn.Module):
    """TorchScript-able mean action: (B, obs_dim) float tensor → (B, act_dim) float32."""

    def __init__(self, policy: GaussianMLPPolicy) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for i, layer in enumerate(policy.layers):
            linear = nn.Linear(layer.in_features, layer.out_features)
            with torch.no_grad():
                linear.weight.copy_(layer.weight.detach().float())
                linear.bias.copy_(layer.bias.detach().float())
            layers.append(linear)
            if i < len(policy.layers) - 1:
                layers.append(nn.Tanh())
        self.net = nn.Sequential(*layers)
        self.register_buffer("in_shift", policy.in_shift.detach().float().clone())
        self.register_buffer("in_scale", policy.in_scale.detach().float().clone())
        self.register_buffer("out_shift", policy.out_shift.detach().float().clone())
        self.register_buffer("out_scale", policy.out_scale.detach().float().clone())
        self.register_buffer("log_std", policy.log_std.detach().float().clone())
        # An inference module: callers get plain tensors (no autograd graph to detach from).
        self.requires_grad_(False)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        x = (observations.to(torch.float32) - self.in_shift) / (self.in_scale + 1e-8)
        return self.net(x) * self.out_scale + self.out_shift


def export_torchscript(policy: GaussianMLPPolicy, path: str | Path) -> Path:
    """Write a TorchScript file of the policy's mean action (log_std kept as a buffer)."""
    return export_policy(policy, path, "torchscript")


def load_any_policy(path: str | Path, *, obs_dim: int | None = None,
                    act_dim: int | None = None) -> GaussianMLPPolicy:
    """A policy from our `.pt` or from a released mjrl/DAPG pickle (restricted import)."""
    path = Path(path)
    if not path.is_file():
        raise PolicyFileError(f"policy file {path} does not exist")
    with path.open("rb") as fh:
        magic = fh.read(2)
    if magic == b"PK":  # torch.save's zip container
        policy, _ = load_policy(path)
        if obs_dim is not None and policy.obs_dim != obs_dim:
            raise PolicyFileError(f"{path}: policy obs_dim {policy.obs_dim}, task needs {obs_dim}")
        if act_dim is not None and policy.act_dim != act_dim:
            raise PolicyFileError(f"{path}: policy act_dim {policy.act_dim}, task needs {act_dim}")
        return policy
    return import_mjrl_policy(path, obs_dim=obs_dim, act_dim=act_dim)
