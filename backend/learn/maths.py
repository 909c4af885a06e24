"""The maths of the learners as small functions with the array shapes in their docstrings.

GAE and discounted returns, conjugate gradient, the NPG normalised step, the DAPG demo weight,
AIRL's discriminator logits, the thesis's reward normaliser (eq. 4.6), state masking and the
z-rotation sample augmentation (thesis 4.2). Everything works on numpy arrays (CG also on
torch tensors). Must not import FastAPI or the store.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from backend.sim.tasks import Task

DEMO_WEIGHT_FORMS = ("max_advantage", "constant")


# ---------------------------------------------------------------------------- returns
def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """Reward-to-go without bootstrap: R_t = Σ_{k≥t} γ^{k−t} r_k.

    rewards (N, T) or (T,) → returns of the same shape. Vectorised over episodes; the loop
    runs over time only.
    """
    r = np.asarray(rewards, dtype=np.float64)
    squeeze = r.ndim == 1
    r = np.atleast_2d(r)
    out = np.empty_like(r)
    running = np.zeros(r.shape[0])
    for t in range(r.shape[1] - 1, -1, -1):
        running = r[:, t] + gamma * running
        out[:, t] = running
    return out[0] if squeeze else out


def gae(rewards: np.ndarray, values: np.ndarray, last_values: np.ndarray, gamma: float,
        lam: float) -> np.ndarray:
    """Generalised advantage estimation (Schulman et al. 2016).

    rewards (N, T), values (N, T) = V(s_t), last_values (N,) = V(s_T) (0 for a terminal
    state) → advantages (N, T), A_t = Σ_k (γλ)^k δ_{t+k} with δ_t = r_t + γV(s_{t+1}) − V(s_t).
    1-d inputs ((T,), (T,), scalar) give a (T,) result.
    """
    r = np.asarray(rewards, dtype=np.float64)
    squeeze = r.ndim == 1
    r = np.atleast_2d(r)
    v = np.atleast_2d(np.asarray(values, dtype=np.float64))
    last = np.atleast_1d(np.asarray(last_values, dtype=np.float64))
    if v.shape != r.shape or last.shape != (r.shape[0],):
        raise ValueError(f"gae: rewards {r.shape}, values {v.shape}, last_values {last.shape} "
                         "do not match (expected (N, T), (N, T), (N,))")
    next_values = np.concatenate([v[:, 1:], last[:, None]], axis=1)
    deltas = r + gamma * next_values - v
    out = np.empty_like(r)
    running = np.zeros(r.shape[0])
    for t in range(r.shape[1] - 1, -1, -1):
        running = deltas[:, t] + gamma * lam * running
        out[:, t] = running
    return out[0] if squeeze else out


def normalise_advantages(advantages: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """(A − mean) / (std + eps), any shape (mjrl's convention)."""
    a = np.asarray(advantages, dtype=np.float64)
    return (a - a.mean()) / (a.std() + eps)


# ---------------------------------------------------------------------------- NPG
def cg_solve(matvec: Callable[[Any], Any], b: Any, iters: int = 10, x0: Any | None = None,
             residual_tol: float = 1e-10) -> Any:
    """Conjugate gradient for A x = b with A symmetric positive definite, given x ↦ A x.

    b (n,) numpy array or torch tensor → x (n,) of the same kind. `iters` CG iterations at
    most (NPG: 10), stopping early when the squared residual falls below `residual_tol`.
    """
    x = b * 0 if x0 is None else x0.clone() if hasattr(x0, "clone") else x0.copy()
    r = b - matvec(x) if x0 is not None else b.clone() if hasattr(b, "clone") else b.copy()
    p = r.clone() if hasattr(r, "clone") else r.copy()
    rdotr = float((r * r).sum())
    for _ in range(iters):
        if rdotr < residual_tol:
            break
        z = matvec(p)
        alpha = rdotr / float((p * z).sum())
        x = x + alpha * p
        r = r - alpha * z
        new_rdotr = float((r * r).sum())
        p = r + (new_rdotr / rdotr) * p
        rdotr = new_rdotr
    return x


def npg_step_size(gradient: Any, direction: Any, normalised_step: float) -> float:
    """Step α of the normalised NPG update θ ← θ + α F⁻¹g (Rajeswaran et al. 2017, eq. 5).

    gradient g (n,), direction F⁻¹g (n,) → α = sqrt(δ / |gᵀ F⁻¹ g|), so that the step's
    quadratic KL estimate ½ α² gᵀF⁻¹g equals δ/2 (mjrl's convention).
    """
    quad = float((gradient * direction).sum())
    return float(np.sqrt(abs(normalised_step / (quad + 1e-20))))


def dapg_demo_weight(iteration: int, lambda0: float, lambda1: float,
                     form: str = "max_advantage", advantages: np.ndarray | None = None) -> float:
    """Weight w of the demonstration term of DAPG's augmented gradient at iteration k.

    `max_advantage` (DAPG paper, eq. 6): w = λ0 · λ1^k · max A over the policy samples
    (`advantages` (N,) required); `constant` (the released mjrl code): w = λ0 · λ1^k, to be
    compared with advantages normalised to unit standard deviation.
    """
    if form not in DEMO_WEIGHT_FORMS:
        raise ValueError(f"demo weight form must be one of {DEMO_WEIGHT_FORMS}, got {form!r}")
    base = lambda0 * lambda1 ** iteration
    if form == "constant":
        return float(base)
    if advantages is None or np.size(advantages) == 0:
        raise ValueError("the max_advantage demo weight needs the policy samples' advantages")
    return float(base * np.max(advantages))


# ---------------------------------------------------------------------------- AIRL
def airl_f(g: np.ndarray, h: np.ndarray, h_next: np.ndarray, gamma: float) -> np.ndarray:
    """AIRL's f(s, s') = g(s) + γ h(s') − h(s). All (N,) → (N,)."""
    return np.asarray(g) + gamma * np.asarray(h_next) - np.asarray(h)


def airl_logits(g: np.ndarray, h: np.ndarray, h_next: np.ndarray, log_pi: np.ndarray,
                gamma: float) -> np.ndarray:
    """Logits of D = exp(f) / (exp(f) + π(a|s)): logit D = f − log π(a|s). All (N,) → (N,).

    sigmoid(logit) = D, and the same expression works elementwise on torch tensors.
    """
    return g + gamma * h_next - h - log_pi


class RewardNormaliser:
    """Thesis eq. 4.6: μ_t = (1−β)μ_{t−1} + β μ_batch, σ_t = (1−β)σ_{t−1} + β σ_batch,
    r_norm = (r − μ_t)/σ_t, with μ_0 = 0 and σ_0 = 1. β = 0 leaves rewards unchanged."""

    def __init__(self, beta: float) -> None:
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"normaliser beta must be in [0, 1], got {beta}")
        self.beta = float(beta)
        self.mu = 0.0
        self.sigma = 1.0

    def update(self, rewards: np.ndarray) -> None:
        """Fold one batch of rewards (any shape) into the moving averages."""
        r = np.asarray(rewards, dtype=np.float64)
        self.mu = (1.0 - self.beta) * self.mu + self.beta * float(r.mean())
        self.sigma = (1.0 - self.beta) * self.sigma + self.beta * float(r.std())

    def normalise(self, rewards: np.ndarray) -> np.ndarray:
        """(r − μ)/σ, same shape as `rewards`."""
        return (np.asarray(rewards, dtype=np.float64) - self.mu) / max(self.sigma, 1e-8)

    def state_dict(self) -> dict[str, float]:
        return {"beta": self.beta, "mu": self.mu, "sigma": self.sigma}

    def load_state_dict(self, state: dict[str, float]) -> None:
        self.beta, self.mu, self.sigma = float(state["beta"]), float(state["mu"]), float(state["sigma"])


def mask_state(observations: np.ndarray, start: int) -> np.ndarray:
    """The reward's view of the state (thesis 4.4): observations (..., obs_dim) →
    (..., obs_dim − start), the task-specific dimensions from `start` on (relocate: the last
    9, i.e. start 30). start 0 keeps everything."""
    obs = np.asarray(observations)
    if not 0 <= start < obs.shape[-1]:
        raise ValueError(f"mask start must be in [0, {obs.shape[-1]}), got {start}")
    return obs[..., start:]


# ---------------------------------------------------------------------------- augmentation
@dataclass(frozen=True)
class RotationFrame:
    """What `rotate_z` needs to know about a task: where its world 3-vectors and base joints
    sit in observations and actions, the base slides' world axes, and the action scaling."""

    obs_vectors: tuple[int, ...]
    slide_obs: tuple[int, ...]
    slide_act: tuple[int, ...]
    slide_axes: np.ndarray  # (k, 3) world axis of each base slide joint
    yaw_obs: int | None
    yaw_act: int | None
    yaw_sign: float  # +1 if the yaw joint turns about world +z, −1 about −z
    act_mean: np.ndarray  # (act_dim,) actuator centre
    act_rng: np.ndarray  # (act_dim,) actuator half range


def rotation_frame(task: Task) -> RotationFrame:
    """The task's RotationFrame, with the base slide/yaw axes read from the MuJoCo model.

    Raises ValueError for tasks without a z-rotation symmetry (hammer, pen)."""
    spec = task.augmentation
    if spec is None:
        raise ValueError(f"task {task.name!r} has no z-rotation augmentation "
                         "(its scene is not symmetric under rotations about z)")
    model = task.model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    axes = []
    for _, _, joint in spec.base_slides:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
        if jid < 0:
            raise ValueError(f"task {task.name!r}: base joint {joint!r} not in the model")
        axes.append(data.xaxis[jid].copy())
    yaw_sign = 1.0
    if spec.base_yaw is not None:
        # The yaw joint is the base hinge whose qpos address is the observation's yaw index.
        hinge = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
                 and model.jnt_qposadr[j] == spec.base_yaw[0]]
        if hinge:
            yaw_sign = 1.0 if data.xaxis[hinge[0]][2] >= 0 else -1.0
    return RotationFrame(
        obs_vectors=tuple(spec.obs_vectors),
        slide_obs=tuple(s[0] for s in spec.base_slides),
        slide_act=tuple(s[1] for s in spec.base_slides),
        slide_axes=np.asarray(axes, dtype=np.float64).reshape(-1, 3),
        yaw_obs=None if spec.base_yaw is None else spec.base_yaw[0],
        # Under velocity control the yaw action is a turning rate, which a rotation of the
        # scene leaves as it is (the slide actions are velocity vectors: rotated, as above).
        yaw_act=(None if spec.base_yaw is None or task.velocity_kv is not None
                 else spec.base_yaw[1]),
        yaw_sign=yaw_sign, act_mean=task.act_mean.copy(), act_rng=task.act_rng.copy())


def rotation_matrices(angles: np.ndarray) -> np.ndarray:
    """angles (N,) radians → (N, 3, 3) rotations about world z (thesis eq. 4.7)."""
    c, s = np.cos(angles), np.sin(angles)
    out = np.zeros((len(angles), 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
    out[:, 2, 2] = 1.0
    return out


def _rotate_slides(values: np.ndarray, axes: np.ndarray, rot: np.ndarray) -> np.ndarray:
    # values (N, k) joint displacements along `axes` (k, 3): their horizontal world offset
    # d = Σ q_i a_i is rotated and mapped back through the (pseudo-)inverse of the axes, so
    # that rotating by θ then by −θ is the identity even for slightly tilted axes.
    flat = axes[:, :2]  # (k, 2)
    world = values @ flat  # (N, 2)
    rotated = np.einsum("nij,nj->ni", rot[:, :2, :2], world)
    return rotated @ np.linalg.pinv(flat)


def rotate_z(frame: RotationFrame, observations: np.ndarray, actions: np.ndarray | None,
             angles: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Rotate states (and their actions) about the world z axis (thesis 4.2).

    observations (N, obs_dim), actions (N, act_dim) or None, angles (N,) radians →
    rotated copies. The world 3-vectors of the observation are rotated; the base slide joint
    values are turned into their world offset, rotated and projected back; the base yaw joint
    gets +θ. Actions (position targets) get the same treatment in actuator units, so that
    the action keeps pointing where it pointed in the rotated scene (velocity targets: the
    slide velocities are rotated, the yaw rate kept). Finger joint angles and
    everything else are copied unchanged. For the hand this is the rotation of the whole
    scene about the vertical axis through the base joints' anchor, exact when the base's
    x-rotation (applied before the yaw in the joint chain) is zero.
    """
    obs = np.array(observations, dtype=np.float64, copy=True)
    angles = np.asarray(angles, dtype=np.float64).reshape(-1)
    if obs.ndim != 2 or angles.shape[0] != obs.shape[0]:
        raise ValueError(f"rotate_z: observations {obs.shape} and angles {angles.shape} "
                         "must be (N, obs_dim) and (N,)")
    rot = rotation_matrices(angles)
    for start in frame.obs_vectors:
        obs[:, start:start + 3] = np.einsum("nij,nj->ni", rot, obs[:, start:start + 3])
    if frame.slide_obs:
        idx = list(frame.slide_obs)
        obs[:, idx] = _rotate_slides(obs[:, idx], frame.slide_axes, rot)
    if frame.yaw_obs is not None:
        obs[:, frame.yaw_obs] += frame.yaw_sign * angles
    if actions is None:
        return obs, None
    act = np.array(actions, dtype=np.float64, copy=True)
    if act.shape[0] != obs.shape[0]:
        raise ValueError(f"rotate_z: {act.shape[0]} actions for {obs.shape[0]} observations")
    if frame.slide_act:
        idx = list(frame.slide_act)
        ctrl = frame.act_mean[idx] + act[:, idx] * frame.act_rng[idx]
        ctrl = _rotate_slides(ctrl, frame.slide_axes, rot)
        act[:, idx] = (ctrl - frame.act_mean[idx]) / frame.act_rng[idx]
    if frame.yaw_act is not None:
        k = frame.yaw_act
        act[:, k] += frame.yaw_sign * angles / frame.act_rng[k]
    return obs, act
