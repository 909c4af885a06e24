"""Policy and value networks (PyTorch, float64) and the numpy snapshot the samplers call.

`GaussianMLPPolicy` is mjrl's Gaussian MLP: tanh hidden layers, input/output normalisation
buffers (a = out_scale · net((s − in_shift)/(in_scale + 1e-8)) + out_shift), a
state-independent log-std with a floor. `PolicySnapshot` is a frozen numpy copy whose matrix
products reduce each row on its own, so a row's action does not depend on the batch it is in:
the samplers' seeding guarantee (same seed → same trajectories in every sampler) rests on it.
`ValueMLP` is mjrl's MLP baseline (clipped observations plus time features).

Must not import FastAPI or the store.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

DTYPE = torch.float64
_LOG_2PI = math.log(2.0 * math.pi)


def _rowwise_linear(x: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    # (B, in) × (out, in) → (B, out), each output a dot product of one row with one weight
    # row. Not BLAS (`x @ weight.T`), whose blocking depends on the batch size and changes the
    # last bits; einsum without `optimize` runs numpy's own sum-of-products loop, the same
    # for every C-ordered row whatever the batch (tests/test_learn_networks.py checks it),
    # and costs a quarter of a broadcast multiply-and-sum (5 against 19 µs for 8 rows of
    # 39 → 32). A Fortran-ordered input takes another loop, hence ascontiguousarray.
    return np.einsum("bi,oi->bo", np.ascontiguousarray(x), weight) + bias


class PolicySnapshot:
    """A frozen numpy float64 copy of a policy: a `BatchPolicy` for the samplers.

    `snapshot(obs (B, obs_dim), noise (B, act_dim) or None) -> actions (B, act_dim)`:
    mean + exp(log_std) · noise, or the mean if noise is None. Batch-invariant.
    """

    def __init__(self, weights: Sequence[np.ndarray], biases: Sequence[np.ndarray],
                 in_shift: np.ndarray, in_scale: np.ndarray, out_shift: np.ndarray,
                 out_scale: np.ndarray, log_std: np.ndarray) -> None:
        self.weights = [np.ascontiguousarray(w, dtype=np.float64) for w in weights]
        self.biases = [np.asarray(b, dtype=np.float64) for b in biases]
        self.in_shift = np.asarray(in_shift, dtype=np.float64)
        self.in_scale = np.asarray(in_scale, dtype=np.float64)
        self.out_shift = np.asarray(out_shift, dtype=np.float64)
        self.out_scale = np.asarray(out_scale, dtype=np.float64)
        self.std = np.exp(np.asarray(log_std, dtype=np.float64))

    def mean(self, observations: np.ndarray) -> np.ndarray:
        """Mean actions (B, act_dim) of observations (B, obs_dim)."""
        h = (np.asarray(observations, dtype=np.float64) - self.in_shift) / (self.in_scale + 1e-8)
        for w, b in zip(self.weights[:-1], self.biases[:-1], strict=True):
            h = np.tanh(_rowwise_linear(h, w, b))
        out = _rowwise_linear(h, self.weights[-1], self.biases[-1])
        return out * self.out_scale + self.out_shift

    def __call__(self, observations: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
        mean = self.mean(observations)
        if noise is None:
            return mean
        return mean + self.std * noise


class GaussianMLPPolicy(nn.Module):
    """π(a|s) = N(μ(s), diag(exp(log_std))²), μ an MLP with tanh hidden layers.

    Parameters: `layers` (Linear, float64) then `log_std` (act_dim,). Buffers: in_shift,
    in_scale (obs_dim,), out_shift, out_scale (act_dim,). The log-std floor `min_log_std` is
    applied after every update (`clamp_log_std_`), as in mjrl.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (32, 32), *,
                 init_log_std: float = 0.0, min_log_std: float = -3.0,
                 seed: int | None = None) -> None:
        super().__init__()
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.min_log_std = float(min_log_std)
        sizes = (self.obs_dim, *self.hidden, self.act_dim)
        with torch.random.fork_rng():
            if seed is not None:
                torch.manual_seed(seed)
            self.layers = nn.ModuleList(nn.Linear(a, b, dtype=DTYPE)
                                        for a, b in itertools.pairwise(sizes))
        with torch.no_grad():  # mjrl: a small last layer, so the first actions stay near the shift
            self.layers[-1].weight.mul_(1e-2)
            self.layers[-1].bias.mul_(1e-2)
        self.log_std = nn.Parameter(torch.full((self.act_dim,), float(init_log_std), dtype=DTYPE))
        self.register_buffer("in_shift", torch.zeros(self.obs_dim, dtype=DTYPE))
        self.register_buffer("in_scale", torch.ones(self.obs_dim, dtype=DTYPE))
        self.register_buffer("out_shift", torch.zeros(self.act_dim, dtype=DTYPE))
        self.register_buffer("out_scale", torch.ones(self.act_dim, dtype=DTYPE))

    # ------------------------------------------------------------ configuration
    def architecture(self) -> dict:
        """What it takes to rebuild this network (stored with exported policies)."""
        return {"obs_dim": self.obs_dim, "act_dim": self.act_dim, "hidden": list(self.hidden),
                "min_log_std": self.min_log_std, "activation": "tanh"}

    def set_normalisation(self, in_shift: np.ndarray, in_scale: np.ndarray,
                          out_shift: np.ndarray, out_scale: np.ndarray) -> None:
        """Set the input/output normalisation buffers (shapes (obs_dim,), (act_dim,))."""
        for name, value in (("in_shift", in_shift), ("in_scale", in_scale),
                            ("out_shift", out_shift), ("out_scale", out_scale)):
            buf = getattr(self, name)
            buf.copy_(torch.as_tensor(np.asarray(value, dtype=np.float64)).reshape(buf.shape))

    def clamp_log_std_(self) -> None:
        """Apply the log-std floor in place."""
        with torch.no_grad():
            self.log_std.clamp_(min=self.min_log_std)

    # ------------------------------------------------------------ distribution
    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        """Mean actions (N, act_dim) of observations (N, obs_dim)."""
        h = (observations - self.in_shift) / (self.in_scale + 1e-8)
        for layer in self.layers[:-1]:
            h = torch.tanh(layer(h))
        return self.layers[-1](h) * self.out_scale + self.out_shift

    def log_prob(self, observations: torch.Tensor, actions: torch.Tensor,
                 mean: torch.Tensor | None = None) -> torch.Tensor:
        """log π(a|s), (N,) for observations (N, obs_dim) and actions (N, act_dim)."""
        mu = self(observations) if mean is None else mean
        z = (actions - mu) * torch.exp(-self.log_std)
        return -0.5 * (z * z).sum(-1) - self.log_std.sum() - 0.5 * self.act_dim * _LOG_2PI

    def entropy(self) -> torch.Tensor:
        """Differential entropy of the (state-independent) Gaussian, a scalar."""
        return self.log_std.sum() + 0.5 * self.act_dim * (1.0 + _LOG_2PI)

    @staticmethod
    def kl(mean_old: torch.Tensor, log_std_old: torch.Tensor, mean_new: torch.Tensor,
           log_std_new: torch.Tensor) -> torch.Tensor:
        """KL(old ‖ new) per sample, (N,) for means (N, act_dim) and log-stds (act_dim,)."""
        var_old, var_new = torch.exp(2 * log_std_old), torch.exp(2 * log_std_new)
        return (log_std_new - log_std_old
                + (var_old + (mean_old - mean_new) ** 2) / (2 * var_new) - 0.5).sum(-1)

    # ------------------------------------------------------------ parameters
    def mean_parameters(self) -> list[nn.Parameter]:
        """The parameters of μ (everything but log_std), in flat-vector order."""
        return [p for layer in self.layers for p in (layer.weight, layer.bias)]

    def flat_parameters(self) -> torch.Tensor:
        """All parameters as one vector: mean parameters, then log_std."""
        return torch.cat([p.detach().reshape(-1) for p in [*self.mean_parameters(), self.log_std]])

    def set_flat_parameters(self, flat: torch.Tensor) -> None:
        """Inverse of flat_parameters (then the log-std floor)."""
        offset = 0
        with torch.no_grad():
            for p in [*self.mean_parameters(), self.log_std]:
                n = p.numel()
                p.copy_(flat[offset:offset + n].reshape(p.shape))
                offset += n
        self.clamp_log_std_()

    # ------------------------------------------------------------ sampler side
    def snapshot(self, log_std_scale: float = 1.0) -> PolicySnapshot:
        """A frozen numpy copy for the samplers; `log_std_scale` multiplies log σ (the
        thesis's exploration temperature, eq. 4.8)."""
        with torch.no_grad():
            return PolicySnapshot(
                weights=[layer.weight.numpy().copy() for layer in self.layers],
                biases=[layer.bias.numpy().copy() for layer in self.layers],
                in_shift=self.in_shift.numpy().copy(), in_scale=self.in_scale.numpy().copy(),
                out_shift=self.out_shift.numpy().copy(), out_scale=self.out_scale.numpy().copy(),
                log_std=self.log_std.numpy().copy() * log_std_scale)

    def mean_action(self, observations: np.ndarray) -> np.ndarray:
        """Numpy convenience: mean actions (N, act_dim) of observations (N, obs_dim)."""
        with torch.no_grad():
            # A copy: trajectories' arrays are read-only, which torch warns about on sharing.
            return self(torch.as_tensor(np.array(observations, dtype=np.float64))).numpy()


def policy_from_architecture(arch: dict) -> GaussianMLPPolicy:
    """An (untrained) policy of the shape described by `GaussianMLPPolicy.architecture()`."""
    activation = arch.get("activation", "tanh")
    if activation != "tanh":
        raise ValueError(f"unsupported policy activation {activation!r} (only tanh)")
    return GaussianMLPPolicy(int(arch["obs_dim"]), int(arch["act_dim"]),
                             tuple(int(h) for h in arch["hidden"]),
                             min_log_std=float(arch.get("min_log_std", -3.0)))


def mlp(sizes: Sequence[int], activation: type[nn.Module] = nn.ReLU) -> nn.Sequential:
    """Linear layers of the given sizes (float64) with `activation` between them."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(a, b, dtype=DTYPE))
        if i < len(sizes) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


class ValueMLP(nn.Module):
    """V(s, t): mjrl's MLP baseline. Features: clip(obs, −10, 10)/10 and (t/1000)^k, k=1..4
    (the time features let a finite-horizon value fall towards the end of the episode)."""

    N_TIME_FEATURES = 4

    def __init__(self, obs_dim: int, hidden: Sequence[int] = (128, 128), *,
                 seed: int | None = None) -> None:
        super().__init__()
        self.obs_dim = int(obs_dim)
        with torch.random.fork_rng():
            if seed is not None:
                torch.manual_seed(seed)
            self.net = mlp((self.obs_dim + self.N_TIME_FEATURES, *hidden, 1), nn.ReLU)

    @classmethod
    def features(cls, observations: np.ndarray, timesteps: np.ndarray) -> np.ndarray:
        """observations (N, obs_dim), timesteps (N,) → features (N, obs_dim + 4)."""
        obs = np.clip(np.asarray(observations, dtype=np.float64), -10.0, 10.0) / 10.0
        t = np.asarray(timesteps, dtype=np.float64).reshape(-1, 1) / 1000.0
        return np.concatenate([obs, t, t ** 2, t ** 3, t ** 4], axis=1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """V of features (N, obs_dim + 4) → (N,)."""
        return self.net(features).squeeze(-1)

    def predict(self, observations: np.ndarray, timesteps: np.ndarray) -> np.ndarray:
        """Numpy V(s, t), (N,)."""
        with torch.no_grad():
            return self(torch.as_tensor(self.features(observations, timesteps))).numpy()
