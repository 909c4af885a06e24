"""Keypoints → Adroit actions: the online retargeter and offline retargeting of a recording.

Per frame (`OnlineRetargeter.step`, thesis 2.3 / DESIGN "Demonstration acquisition"):

1. validate (shape, finite, bone lengths, strictly increasing time); a bad frame raises
   `KeypointError` and leaves every piece of state untouched;
2. mirror a left hand; hold landmarks whose confidence is below `min_confidence` at their
   last value (occlusion);
3. one-euro filter the landmarks (tracking jitter; it lags little when the hand moves fast);
4. size the hand to the robot's (`HandCalibration`) and map it to the table (`WorkspaceMapping`);
5. base: Umeyama fit of the wrist + knuckle pattern, one-euro filtered as a pose (its
   orientation more strongly: the base pivots half a metre behind the palm) → six base
   joint targets, clamped to the base ranges (pen's fixed wrist mount: → the two wrist
   joint targets, backend.retarget.wrist_mount);
6. fingers: mink IK of the 16 finger targets in the frame of this frame's own palm fit,
   warm-started; the DIP joints are kept inside the band the Adroit coupling tendons allow,
   and the joint targets are one-euro smoothed;
7. control: the control mode turns the 30 joint targets (and their rates) into an action,
   compensating the Adroit servos (position) or as velocity targets (velocity);
8. PSO (optional): while the palm is within `activation_distance` of the object, the swarm
   refines the joint targets by simulating candidates forward from the current state.

The caller steps the simulation with the returned action (`control.apply(sim, action)`), so
the studio, the CLI and the benchmark share this object. `retarget_frames` runs it over a
whole recording and returns a `Trajectory` with the keypoints and PSO activity filled in.

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field

from backend.core.settings_model import SettingsModel
from backend.core.trajectory import Trajectory
from backend.retarget import keypoints as K
from backend.retarget.alignment import (
    AlignmentError,
    WorkspaceMapping,
    fit_palm,
    rotation_exp,
    rotation_log,
)
from backend.retarget.calibration import HandCalibration
from backend.retarget.control import CONTROL_MODES, ControlMode, make_control
from backend.retarget.ik import FINGER_JOINTS as IK_FINGER_JOINTS
from backend.retarget.ik import IK_TARGETS, FingerIK, HandKinematics, IKConfig, IKError
from backend.retarget.pso import GraspPSO, PSOConfig
from backend.retarget.wrist_mount import hand_mount
from backend.sim.env import Simulation
from backend.sim.rollout import Rollout
from backend.sim.tasks import Task

log = logging.getLogger(__name__)

# Adroit coupling tendons T_*J1c keep 0.00705·J0 − 0.00805·J1 within ±0.001 (DIP follows PIP).
_COUPLING = (0.00705, 0.00805, 0.001)


#: A filter cut-off frequency, Hz (the filters divide by it; the control loop runs at 100 Hz).
_CutoffHz = Annotated[float, Field(gt=0.0, le=1000.0)]
#: How much a one-euro filter's cut-off grows with speed.
_Beta = Annotated[float, Field(ge=0.0, le=1000.0)]


class FilterConfig(SettingsModel):
    """One-euro filter on the landmarks (Casiez et al. 2012)."""

    min_cutoff_hz: _CutoffHz = 3.0
    """Cut-off at rest: lower removes more jitter from a still hand."""
    beta: _Beta = 2.0
    """Cut-off increase per m/s of landmark speed: higher lags less in fast motion."""
    d_cutoff_hz: _CutoffHz = 5.0
    """Cut-off of the speed estimate."""
    enabled: bool = True
    """Switch the filter off for already-smooth input."""


class PoseFilterConfig(SettingsModel):
    """One-euro filter on the fitted palm pose. Orientation gets its own, stronger one: the
    base pivots 0.5 m behind the palm, so every milliradian of orientation jitter moves the
    base slides by half a millimetre."""

    position_min_cutoff_hz: _CutoffHz = 4.0
    """Cut-off of the palm position at rest."""
    position_beta: _Beta = 10.0
    """Cut-off increase per m/s of palm speed."""
    rotation_min_cutoff_hz: _CutoffHz = 0.5
    """Cut-off of the palm orientation at rest."""
    rotation_beta: _Beta = 0.3
    """Cut-off increase per rad/s of palm rotation."""
    d_cutoff_hz: _CutoffHz = 5.0
    """Cut-off of the speed estimates."""
    enabled: bool = True
    """Switch the pose filter off."""


class RetargetConfig(SettingsModel):
    """Everything that decides how a session's keypoints become actions (stored with demos)."""

    control: Literal[CONTROL_MODES] = "position"
    """Control mode: position (default) or velocity (thesis 5.1)."""
    pso_enabled: bool = True
    """Refine grasps with PSO while the palm is near the object."""
    pso: PSOConfig = Field(default_factory=PSOConfig)
    """PSO settings."""
    ik: IKConfig = Field(default_factory=IKConfig)
    """Finger IK settings."""
    filter: FilterConfig = Field(default_factory=FilterConfig)
    """Landmark smoothing."""
    pose_filter: PoseFilterConfig = Field(default_factory=PoseFilterConfig)
    """Palm pose smoothing (drives the base)."""
    wrist_pose_filter: PoseFilterConfig = Field(default_factory=lambda: PoseFilterConfig(
        rotation_min_cutoff_hz=2.0, rotation_beta=1.0))
    """Palm pose smoothing of a hand on a fixed wrist mount (pen: drives the wrist, which
    pivots at the palm, so it need not be as strong as the arm's; in-hand rotation needs
    the wrist's motion fast: backend.retarget.wrist_mount)."""
    joint_filter: FilterConfig = Field(default_factory=lambda: FilterConfig(
        min_cutoff_hz=2.0, beta=0.5, d_cutoff_hz=5.0))
    """One-euro smoothing of the finger joint targets after IK (rad, rad/s): the IK follows
    its targets exactly, so tracker jitter would otherwise shake the fingers."""
    min_confidence: float = Field(0.3, ge=0.0, le=1.0)
    """Landmarks below this confidence keep their last value."""
    max_joint_rate: float = Field(20.0, gt=0.0, le=1000.0)
    """Clip of the target rates fed forward (rad/s or m/s), against tracking spikes."""
    target_rate_cutoff_hz: float = Field(0.0, ge=0.0, le=1000.0)
    """Low-pass cut-off of the joint-target rates q̇* the control mode feeds forward (first
    order, per joint; 0, the default: the raw frame-to-frame difference). The rate terms
    (the finger servos' damping feed-forward, the base's velocity feedback on q̇* − q̇) turn
    millimetres of tracking noise differenced at 100 Hz into the recorded action's jitter
    (synthetic demonstrator, 6 mm noise: 0.10 of the base's mean |a_t − a_t−1|), and 3 Hz
    cuts that jitter to 0.04. It is off by default because what the demos are for got worse
    with it: DAPG on 25 demos of `dexstudio demonstrate --seed 7` reached 90 % within 100
    iterations on 3 of 3 training seeds without it (iterations 61, 68, 84) and on 0 of 2
    with 3 Hz (0.76 and 0.72 at best), while BC stays at 0 % either way
    (docs/demonstrating.md)."""
    first_frame_ik_iterations: int = Field(30, ge=1, le=1000)
    """IK iterations for the first frame (no warm start yet)."""
    bone_limits: K.BoneLimits = Field(default_factory=K.BoneLimits)
    """Plausible bone lengths for validation."""


@dataclass
class StepTimings:
    """Where one frame's time went (milliseconds) and whether PSO refined it."""

    prepare_ms: float = 0.0  # validation, filter, calibration, workspace mapping, base fit
    ik_ms: float = 0.0
    control_ms: float = 0.0
    pso_ms: float = 0.0
    total_ms: float = 0.0
    pso_active: bool = False
    pso_energy_gain: float = 0.0
    base_clamped: bool = False


class OneEuroFilter:
    """Vectorised one-euro filter of points (N, 3) or a flat vector; `peek` is pure,
    `commit` keeps."""

    def __init__(self, config: FilterConfig) -> None:
        self.config = config
        self.x: np.ndarray | None = None
        self.dx: np.ndarray | None = None

    @staticmethod
    def _alpha(cutoff: np.ndarray | float, dt: float) -> np.ndarray | float:
        tau = 1.0 / (2.0 * math.pi * cutoff)
        return 1.0 / (1.0 + tau / dt)

    def peek(self, x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        if self.x is None or not self.config.enabled:
            return x.copy(), np.zeros_like(x)
        cfg = self.config
        dx = (x - self.x) / dt
        a_d = self._alpha(cfg.d_cutoff_hz, dt)
        dx_hat = a_d * dx + (1.0 - a_d) * self.dx
        # Speed per point for (N, 3) positions, per coordinate for a flat vector (joints).
        speed = (np.abs(dx_hat) if x.ndim == 1
                 else np.linalg.norm(dx_hat, axis=-1, keepdims=True))
        a = self._alpha(cfg.min_cutoff_hz + cfg.beta * speed, dt)
        return a * x + (1.0 - a) * self.x, dx_hat

    def commit(self, x: np.ndarray, dx: np.ndarray) -> None:
        self.x, self.dx = x, dx

    def reset(self) -> None:
        self.x = self.dx = None


class PalmPoseFilter:
    """One-euro filtering of a pose: position in R³, orientation on SO(3) (pure `peek`)."""

    def __init__(self, config: PoseFilterConfig) -> None:
        self.config = config
        self.state: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    def peek(self, rot: np.ndarray, pos: np.ndarray, dt: float
             ) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
        cfg = self.config
        if self.state is None or not cfg.enabled:
            state = (rot, pos, np.zeros(3), np.zeros(3))
            return rot, pos, state
        rot0, pos0, dpos0, drot0 = self.state
        alpha = OneEuroFilter._alpha
        a_d = alpha(cfg.d_cutoff_hz, dt)
        dpos = a_d * (pos - pos0) / dt + (1.0 - a_d) * dpos0
        a = alpha(cfg.position_min_cutoff_hz + cfg.position_beta * np.linalg.norm(dpos), dt)
        pos_f = pos0 + a * (pos - pos0)
        delta = rotation_log(rot0.T @ rot)
        drot = a_d * delta / dt + (1.0 - a_d) * drot0
        a = alpha(cfg.rotation_min_cutoff_hz + cfg.rotation_beta * np.linalg.norm(drot), dt)
        rot_f = rot0 @ rotation_exp(a * delta)
        return rot_f, pos_f, (rot_f, pos_f, dpos, drot)

    def commit(self, state: tuple[np.ndarray, ...]) -> None:
        self.state = state  # type: ignore[assignment]

    def reset(self) -> None:
        self.state = None


class OnlineRetargeter:
    """One demonstrator session: keypoint frames in, actions for `sim` out.

    `sim` is the session's simulation (the retargeter reads its state for the servo
    compensation and forks it for PSO; the caller steps it). `calibration` sizes this
    demonstrator's hand; `workspace` maps the tracker to the table.
    """

    def __init__(self, task: Task, sim: Simulation, *, config: RetargetConfig | None = None,
                 calibration: HandCalibration | None = None,
                 workspace: WorkspaceMapping | None = None,
                 control: ControlMode | None = None, realtime: bool = False) -> None:
        self.task = task
        self.sim = sim
        #: Driven by a real-time loop (the studio): pipelined PSO then applies whatever
        #: refinement has finished instead of waiting for it (PSOConfig.pipeline_lag_steps).
        self.realtime = realtime
        self.config = config or RetargetConfig()
        self.calibration = calibration or HandCalibration()
        self.workspace = workspace or WorkspaceMapping()
        self.control = control or make_control(self.config.control)
        self.control.configure(sim)
        self.hand = HandKinematics(task)
        self.base = hand_mount(sim.model)  # the arm's base joints, or pen's wrist
        self.ik = FingerIK(self.hand, self.config.ik)
        self._robot_palm = self.hand.palm_points
        self._robot_palm_centroid = self._robot_palm.mean(axis=0)
        self._ik_targets = list(IK_TARGETS)
        self._palm_rows = list(K.PALM_POINTS)
        self.dt = sim.model.opt.timestep * sim.frame_skip
        # Actuator order: the arm's base joints (relocate 6, door 4, hammer 2), 2 wrist,
        # 22 fingers; on a fixed wrist mount (pen) the mount's joints are the 2 wrist ones.
        n_base = self.base.n_joints
        n_fingers = len(IK_FINGER_JOINTS)
        self._base_cols = np.arange(n_base)
        # Held straight (0) unless the arm's wrist joins the base fit (hammer); none left
        # over on a wrist mount, whose base columns are the wrist.
        self._wrist_cols = np.arange(n_base, sim.model.nu - n_fingers)
        self._finger_cols = np.arange(sim.model.nu - n_fingers, sim.model.nu)
        self.pso: GraspPSO | None = None
        if self.config.pso_enabled:
            self.pso = GraspPSO(task, sim, self.control, self.config.pso)
        self._filter = OneEuroFilter(self.config.filter)
        self._pose_filter = PalmPoseFilter(getattr(self.config, self.base.pose_filter_setting))
        self._joint_filter = OneEuroFilter(self.config.joint_filter)
        self._clock = K.TimeChecker()
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Start a new episode (after `sim.reset`): forget filter, clock, warm starts."""
        self._filter.reset()
        self._pose_filter.reset()
        self._joint_filter.reset()
        self._clock.reset()
        self.ik.reset()
        self.control.reset()
        if self.pso is not None:
            self.pso.reset()
        self._raw_last: np.ndarray | None = None
        self._q_target: np.ndarray | None = None
        self._qd_target: np.ndarray | None = None
        self.last_alignment = None
        self.frames = 0

    def close(self) -> None:
        """Release the PSO worker threads (the retargeter is unusable afterwards)."""
        if self.pso is not None:
            self.pso.close()

    @property
    def q_target(self) -> np.ndarray | None:
        """The current joint targets (actuator order, one per actuator: relocate 30, door
        28), None before the first frame."""
        return None if self._q_target is None else self._q_target.copy()

    # ------------------------------------------------------------------ per frame
    def _prepare(self, frame: K.KeypointFrame) -> tuple[np.ndarray, float, np.ndarray, Any]:
        """Everything that can reject a frame, without touching state."""
        K.validate_frame(frame, self.config.bone_limits)
        self._clock.check(frame.t)
        raw = frame.keypoints
        if frame.handedness == "left":
            raw = K.mirror_to_right(raw)
        if self._raw_last is not None:
            occluded = frame.confidence < self.config.min_confidence
            if occluded.any():
                raw = np.where(occluded[:, None], self._raw_last, raw)
        dt = self.dt if self._clock.last_t is None else float(frame.t - self._clock.last_t)
        filtered, speed = self._filter.peek(raw, dt)
        world = self.workspace.to_world(self.calibration.apply(filtered))
        if not np.all(np.isfinite(world)):
            raise K.KeypointError("keypoints map to non-finite world positions")
        try:
            fit = fit_palm(world[self._palm_rows], self._robot_palm)
        except AlignmentError as exc:
            raise K.KeypointError(f"wrist and knuckles do not define a hand pose: {exc}") from exc
        rot, centroid, pose_state = self._pose_filter.peek(fit.rotation, fit.centroid, dt)
        previous = self.last_alignment
        alignment = self.base.align(rot, centroid, self._robot_palm, scale=fit.scale,
                                    rms_m=fit.rms_m,
                                    start=None if previous is None else previous.base)
        # The finger targets are taken relative to this frame's own palm fit, not the
        # smoothed one that drives the base: a lagging palm frame would rotate every
        # finger target and the IK would bend the fingers to follow.
        translation = fit.centroid - fit.rotation @ self._robot_palm_centroid
        targets = (world[self._ik_targets] - translation) @ fit.rotation
        return raw, dt, np.stack([filtered, speed]), (alignment, targets, pose_state)

    def _couple_distal(self, q_fingers: np.ndarray) -> np.ndarray:
        a, b, tol = _COUPLING
        for j1 in (2, 6, 10, 15):  # FFJ1, MFJ1, RFJ1, LFJ1 within the 22 finger joints
            lo = (b * q_fingers[j1] - tol) / a
            hi = (b * q_fingers[j1] + tol) / a
            q_fingers[j1 + 1] = min(max(q_fingers[j1 + 1], lo), hi)
        return q_fingers

    def step(self, frame: K.KeypointFrame | None) -> tuple[np.ndarray, StepTimings]:
        """Action for the next control step.

        `frame=None` holds the last targets (no new tracker frame this control tick).
        Raises KeypointError for an invalid frame; the retargeter's state is then unchanged.
        """
        timings = StepTimings()
        t0 = time.perf_counter()
        if frame is None:
            if self._q_target is None:
                raise K.KeypointError("no keypoint frame received yet; nothing to hold")
            q_target = self._q_target
            qd_target = np.zeros_like(q_target)
        else:
            raw, dt, (filtered, speed), (alignment, targets, pose_state) = self._prepare(frame)
            t_align = time.perf_counter()
            timings.prepare_ms = (t_align - t0) * 1e3
            first = self._q_target is None
            iterations = self.config.first_frame_ik_iterations if first else None
            try:
                q_fingers = self._couple_distal(self.ik.solve(targets, iterations=iterations))
            except IKError as exc:
                raise K.KeypointError(f"no finger pose fits this frame: {exc}") from exc
            q_fingers, q_fingers_rate = self._joint_filter.peek(q_fingers, dt)
            timings.ik_ms = (time.perf_counter() - t_align) * 1e3
            q_target = np.zeros(self.sim.model.nu)
            q_target[self._base_cols] = self.base.actuated(alignment.base.q)
            if self._wrist_cols.size:
                q_target[self._wrist_cols] = alignment.base.wrist
            q_target[self._finger_cols] = q_fingers
            if first:
                qd_target = np.zeros_like(q_target)
            else:
                rate = self.config.max_joint_rate
                qd_target = np.minimum(np.maximum((q_target - self._q_target) / max(dt, 1e-4),
                                                  -rate), rate)
                cutoff = self.config.target_rate_cutoff_hz
                if cutoff > 0 and self._qd_target is not None:
                    alpha = OneEuroFilter._alpha(cutoff, max(dt, 1e-4))
                    qd_target = alpha * qd_target + (1.0 - alpha) * self._qd_target
            # Commit: from here on the frame is accepted.
            self._clock.accept(frame.t)
            self._filter.commit(filtered, speed)
            self._pose_filter.commit(pose_state)
            self._joint_filter.commit(q_fingers, q_fingers_rate)
            self._raw_last = raw
            self._q_target = q_target
            self._qd_target = qd_target
            self.last_alignment = alignment
            self.frames += 1
            timings.base_clamped = alignment.base.clamped
        t_ctrl = time.perf_counter()
        action = self.control.command(self.sim, q_target, qd_target)
        t_pso = time.perf_counter()
        timings.control_ms = (t_pso - t_ctrl) * 1e3
        if self.pso is not None and self.pso.active(self.sim, q_target):
            result = (self.pso.pipeline_step(self.sim, q_target, action, realtime=self.realtime)
                      if self.pso.pipelined else self.pso.refine(self.sim, q_target, action))
            if result is not None:  # pipelined: None until the first refinement is done
                action = result.action
                timings.pso_energy_gain = result.seed_energy - result.energy
            timings.pso_active = True
            timings.pso_ms = (time.perf_counter() - t_pso) * 1e3
        elif self.pso is not None:
            self.pso.idle()
        timings.total_ms = (time.perf_counter() - t0) * 1e3
        return action, timings


# ---------------------------------------------------------------------- offline
@dataclass
class EpisodeStats:
    """Summary of a retargeted episode."""

    steps: int
    success: bool
    score: float
    pso_steps: int
    mean_step_ms: float
    mean_pso_step_ms: float
    rejected_frames: int
    control_hz: float


def frames_to_ticks(frames: Sequence[K.KeypointFrame], dt: float,
                    steps: int | None = None) -> list[K.KeypointFrame | None]:
    """Zero-order hold of a recording onto control ticks: the newest frame at or before each
    tick, None where no new frame arrived (the retargeter then holds)."""
    if not frames:
        return []
    t0 = frames[0].t
    n = steps if steps is not None else math.ceil((frames[-1].t - t0) / dt - 1e-9) + 1
    ticks: list[K.KeypointFrame | None] = []
    index = 0
    for k in range(n):
        t_tick = t0 + k * dt + 1e-9
        newest = None
        while index < len(frames) and frames[index].t <= t_tick:
            newest = frames[index]
            index += 1
        ticks.append(newest)
    return ticks


def run_episode(retargeter: OnlineRetargeter, frames: Iterable[K.KeypointFrame | None],
                init_state: dict[str, np.ndarray], *, keep_going_on_error: bool = True,
                on_step: Callable[[StepTimings, float], None] | None = None
                ) -> tuple[Trajectory, EpisodeStats]:
    """Retarget a sequence of control-tick frames from `init_state` into a Trajectory.

    Invalid frames are logged and held over (a tracker glitch must not end a demonstration)
    unless `keep_going_on_error` is False; the keypoints stored for a held step are the last
    accepted ones. `on_step(timings, step_ms)` is called after every simulated step
    (step_ms: retargeting + simulation), with the simulation in its new state.
    """
    sim, task, control = retargeter.sim, retargeter.task, retargeter.control
    episode = Rollout(sim, init_state, apply=control.apply)
    retargeter.reset()
    kps, pso_flags = [], []
    step_ms, pso_ms, rejected = [], [], 0
    last_kp = None
    for frame in frames:
        try:
            action, timings = retargeter.step(frame)
            if frame is not None:
                last_kp = frame.keypoints
        except K.KeypointError as exc:
            if not keep_going_on_error:
                raise
            rejected += 1
            if retargeter.q_target is None:
                log.warning("frame rejected before any was accepted, skipped: %s", exc)
                continue
            log.warning("frame rejected, holding the last targets: %s", exc)
            action, timings = retargeter.step(None)
        if last_kp is None:
            continue  # nothing tracked yet: no step to record
        t_sim = time.perf_counter()
        episode.step(action)
        sim_ms = (time.perf_counter() - t_sim) * 1e3
        kps.append(last_kp)
        pso_flags.append(timings.pso_active)
        step_ms.append(timings.total_ms + sim_ms)
        if timings.pso_active:
            pso_ms.append(timings.total_ms + sim_ms)
        if on_step is not None:
            on_step(timings, timings.total_ms + sim_ms)
    if not episode.t:
        raise K.KeypointError("the recording has no valid frame")
    traj = episode.trajectory(keypoints=np.array(kps), pso_active=np.array(pso_flags))
    mean_ms = float(np.mean(step_ms))
    stats = EpisodeStats(steps=traj.length, success=task.episode_success(traj.goal_achieved),
                         score=traj.score, pso_steps=int(np.sum(pso_flags)),
                         mean_step_ms=mean_ms,
                         mean_pso_step_ms=float(np.mean(pso_ms)) if pso_ms else 0.0,
                         rejected_frames=rejected, control_hz=1e3 / mean_ms)
    return traj, stats


def retarget_frames(task: Task, frames: Sequence[K.KeypointFrame],
                    init_state: dict[str, np.ndarray], *, config: RetargetConfig | None = None,
                    calibration: HandCalibration | None = None,
                    workspace: WorkspaceMapping | None = None, steps: int | None = None
                    ) -> tuple[Trajectory, EpisodeStats]:
    """Offline retargeting of a whole recording (with or without PSO, per `config`)."""
    sim = Simulation(task)
    sim.reset(init_state)
    retargeter = OnlineRetargeter(task, sim, config=config, calibration=calibration,
                                  workspace=workspace)
    try:
        ticks = frames_to_ticks(list(frames), retargeter.dt, steps)
        return run_episode(retargeter, ticks, init_state)
    finally:
        retargeter.close()
