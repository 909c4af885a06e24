"""Import the released DAPG (mjrl) policy pickles without running them (demo pickles are
read by backend.store.formats; both through backend.core.safe_pickle).

The pickles reference mjrl and torch classes (`mjrl.policies.gaussian_mlp.MLP`, torch.nn
modules, storage rebuild functions). Plain `pickle.load` would import and call whatever a file
names, so the restricted unpickler admits only an explicit allow-list: mjrl and
torch.nn classes become inert stand-ins that only record their state; tensor rebuild functions
are replaced by our own; the serialised storages inside (`torch.storage._load_from_bytes`) are
decoded with `torch.load(weights_only=True)`; numpy arrays use numpy's own reconstructors.
Anything else is refused with `UnsafePickleError` before it is called. The recorded weights
are then copied into a `GaussianMLPPolicy` (same normalisation and tanh MLP as mjrl's
FCNetwork). Must not import FastAPI or the store.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from backend.core.safe_pickle import NUMPY_GLOBALS, UnsafePickleError, restricted_loads
from backend.learn.networks import GaussianMLPPolicy


class MjrlImportError(ValueError):
    """The pickle was read safely but is not a policy/demo file we understand."""


class InertObject:
    """Stand-in for an mjrl or torch.nn class: keeps the pickled state, runs no code."""

    def __init__(self, *args: Any) -> None:
        self.init_args = args
        self.state: Any = None

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def get(self, key: str, default: Any = None) -> Any:
        return self.state.get(key, default) if isinstance(self.state, dict) else default


def _stand_in(qualname: str) -> type:
    return type(qualname.rsplit(".", 1)[-1], (InertObject,), {"pickled_name": qualname})


class _TorchFunctions:
    """Stand-in for torch._C._VariableFunctions: attribute lookups give names, not code."""


_ALLOWED_ACTIVATIONS = ("tanh", "relu")


def _safe_getattr(obj: Any, name: str) -> str:
    # The only getattr the mjrl pickles use: getattr(torch._C._VariableFunctions, "tanh").
    if obj is _TorchFunctions and name in _ALLOWED_ACTIVATIONS:
        return name
    raise UnsafePickleError(f"getattr({obj!r}, {name!r}) is not allowed")


def _thnn_backend() -> None:
    return None


def _load_storage(payload: bytes) -> Any:
    if not isinstance(payload, bytes):
        raise UnsafePickleError("storage payload must be bytes")
    with warnings.catch_warnings():
        # the legacy format decodes to a TypedStorage, whose deprecation warning is noise here
        warnings.filterwarnings("ignore", message=".*TypedStorage is deprecated.*")
        storage = torch.load(io.BytesIO(payload), weights_only=True)
    if not isinstance(storage, torch.storage.TypedStorage | torch.UntypedStorage):
        raise UnsafePickleError(f"storage payload decoded to {type(storage).__name__}")
    return storage


def _rebuild_tensor(storage: Any, offset: int, size: tuple, stride: tuple, *_: Any) -> torch.Tensor:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*TypedStorage is deprecated.*")
        dtype = storage.dtype
        untyped = storage.untyped() if isinstance(storage, torch.storage.TypedStorage) else storage
    flat = torch.empty((0,), dtype=dtype).set_(untyped, int(offset), tuple(size), tuple(stride))
    return flat.clone()


def _rebuild_parameter(data: torch.Tensor, *_: Any) -> torch.Tensor:
    if not isinstance(data, torch.Tensor):
        raise UnsafePickleError("parameter data must be a tensor")
    return data


_MJRL_GLOBALS: dict[tuple[str, str], Any] = {
    **NUMPY_GLOBALS,
    ("mjrl.policies.gaussian_mlp", "MLP"): _stand_in("mjrl.policies.gaussian_mlp.MLP"),
    ("mjrl.utils.fc_network", "FCNetwork"): _stand_in("mjrl.utils.fc_network.FCNetwork"),
    ("torch.nn.modules.container", "ModuleList"): _stand_in("torch.nn.ModuleList"),
    ("torch.nn.modules.container", "Sequential"): _stand_in("torch.nn.Sequential"),
    ("torch.nn.modules.linear", "Linear"): _stand_in("torch.nn.Linear"),
    ("torch.nn.modules.activation", "Tanh"): _stand_in("torch.nn.Tanh"),
    ("torch.nn.backends.thnn", "_get_thnn_function_backend"): _thnn_backend,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch.storage", "_load_from_bytes"): _load_storage,
    ("torch._C", "_VariableFunctions"): _TorchFunctions,
    ("builtins", "getattr"): _safe_getattr,
}


# ============================================================================ policies
def _array(value: Any, name: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().to(torch.float64).numpy().copy()
    if isinstance(value, np.ndarray):
        return value.astype(np.float64)
    raise MjrlImportError(f"mjrl policy: {name} is a {type(value).__name__}, expected an array")


def _linear_layers(network: InertObject) -> list[tuple[np.ndarray, np.ndarray]]:
    modules = network.get("_modules") or {}
    container = modules.get("fc_layers")
    if not isinstance(container, InertObject):
        raise MjrlImportError("mjrl policy: model has no fc_layers")
    layers = []
    for key, layer in (container.get("_modules") or {}).items():
        params = layer.get("_parameters") if isinstance(layer, InertObject) else None
        if not params or "weight" not in params or "bias" not in params:
            raise MjrlImportError(f"mjrl policy: fc layer {key} has no weight/bias")
        layers.append((_array(params["weight"], f"layer {key} weight"),
                       _array(params["bias"], f"layer {key} bias")))
    if not layers:
        raise MjrlImportError("mjrl policy: no layers")
    return layers


def policy_from_mjrl_bytes(data: bytes, *, obs_dim: int | None = None,
                           act_dim: int | None = None) -> GaussianMLPPolicy:
    """A GaussianMLPPolicy from the bytes of an mjrl `MLP` pickle (restricted unpickling)."""
    root = restricted_loads(data, _MJRL_GLOBALS)
    if not isinstance(root, InertObject) or getattr(root, "pickled_name", "") != \
            "mjrl.policies.gaussian_mlp.MLP":
        raise MjrlImportError(f"not an mjrl Gaussian MLP policy (top object {type(root).__name__})")
    network = root.get("model")
    if not isinstance(network, InertObject):
        raise MjrlImportError("mjrl policy: missing model")
    activation = network.get("nonlinearity", "tanh")
    if activation != "tanh":
        raise MjrlImportError(f"mjrl policy: unsupported nonlinearity {activation!r}")
    layers = _linear_layers(network)
    n_obs, n_act = layers[0][0].shape[1], layers[-1][0].shape[0]
    for i in range(1, len(layers)):
        if layers[i][0].shape[1] != layers[i - 1][0].shape[0]:
            raise MjrlImportError(f"mjrl policy: layer {i} does not fit layer {i - 1}")
    if obs_dim is not None and n_obs != obs_dim:
        raise MjrlImportError(f"mjrl policy has obs_dim {n_obs}, the task needs {obs_dim}")
    if act_dim is not None and n_act != act_dim:
        raise MjrlImportError(f"mjrl policy has act_dim {n_act}, the task needs {act_dim}")
    log_std = _array(root.get("log_std"), "log_std").reshape(-1)
    if log_std.shape != (n_act,):
        raise MjrlImportError(f"mjrl policy: log_std has shape {log_std.shape}")
    policy = GaussianMLPPolicy(n_obs, n_act, tuple(w.shape[0] for w, _ in layers[:-1]),
                               min_log_std=float(root.get("min_log_std", -3.0)))
    with torch.no_grad():
        for layer, (w, b) in zip(policy.layers, layers, strict=True):
            layer.weight.copy_(torch.as_tensor(w))
            layer.bias.copy_(torch.as_tensor(b))
        policy.log_std.copy_(torch.as_tensor(log_std))
    policy.set_normalisation(
        _array(network.get("in_shift"), "in_shift"), _array(network.get("in_scale"), "in_scale"),
        _array(network.get("out_shift"), "out_shift"), _array(network.get("out_scale"), "out_scale"))
    return policy


def import_mjrl_policy(path: str | Path, *, obs_dim: int | None = None,
                       act_dim: int | None = None) -> GaussianMLPPolicy:
    """Load a released DAPG policy pickle (e.g. `relocate-v0.pickle`) as our policy."""
    return policy_from_mjrl_bytes(Path(path).read_bytes(), obs_dim=obs_dim, act_dim=act_dim)
