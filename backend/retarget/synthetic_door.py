"""A synthetic human demonstrator for door: keypoint streams for tests and benchmarks.

The same person as relocate's (backend.retarget.synthetic: a hand of its own size and
proportions, tracking noise, self-occlusion errors, latency, misjudged positions, phase and
closure-timing jitter, closing without haptic feedback by a noisy margin past visual contact),
doing what the DAPG human door demonstrators do: reach over the lever handle, close the hand
on it, turn the latch by rolling the forearm, pull the door open along its arc and let go
half-way through the pull, drawing the arm back, so that the door swings on by itself. Its
frames go through exactly the tracker path of relocate's (`TrackedDemonstrator.episode`):
validation, calibration, alignment, IK, control, PSO.

What it has measured, from the 25 DAPG human door demos (data/dapg/door-v0_demos.pickle),
over the steps where they turn the latch: the finger posture of a hand on the handle
(`HANDLE_POSTURE`, their mean finger joints), where the palm's grasp site sits relative to the
handle in the latch's frame (`PALM_ON_HANDLE`) and how far the forearm's roll trails the latch
(`ROLL_LAG_RAD`). The door opens only once the latch is turned most of its 1.8 rad (the human
demos start to swing it at 1.2–1.8 rad), so it turns the latch to `latch_turn_rad` before it
pulls.

Why it lets go: held all the way, the door stops where the arm's reach ends (base yaw at its
±0.75 limit, door at 1.05–1.25 rad for most placements) and success needs 1.35 rad. The
released DAPG door policy pulls the door to 7 rad/s, opens the hand at about 1.1 rad while
its arm retracts and unrolls, and the door swings on to its 1.57 stop; the human demos fling
it at about 4 rad/s. This demonstrator opens its hand `release_frac` of the way through the
pull and slides the forearm back `retract_m`, out of the swinging door's way (held on, the
door opened in none of the benchmark's first 10 scenes even without any imperfection; letting
go, in 10 of the first 20 with them all; docs/demonstrating.md).

It plans the handle's path with its own (misjudged) copy of the door: for each moment, the
latch and hinge angles it means to have reached, the handle pose they give, and the base
joints that put its palm there (ARTz, ARRx, ARRy solved for the palm position, ARRz from the
latch: door's arm has no sideways or vertical slide).

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Annotated

import mujoco
import numpy as np
from pydantic import Field

from backend.retarget.alignment import WorkspaceMapping, rot_xyz
from backend.retarget.synthetic import (
    SQUEEZE,
    DemonstratorConfig,
    TrackedDemonstrator,
    _Duration,
    _min_jerk,
    _Pause,
    _posture,
)
from backend.sim import constants as C
from backend.sim.tasks import Task

# Mean finger joints of the DAPG human demonstrators while they turn the latch (hand on the
# lever handle, fingers hooked over it), measured in this simulator.
HANDLE_POSTURE = _posture({
    "FFJ3": -0.12, "FFJ2": 0.61, "FFJ1": 0.53, "FFJ0": 0.54,
    "MFJ3": -0.02, "MFJ2": 0.84, "MFJ1": 0.61, "MFJ0": 0.60,
    "RFJ3": -0.10, "RFJ2": 0.64, "RFJ1": 0.71, "RFJ0": 0.77,
    "LFJ4": 0.13, "LFJ3": -0.21, "LFJ2": 0.52, "LFJ1": 0.68, "LFJ0": 0.66,
    "THJ4": 0.36, "THJ3": 1.14, "THJ2": 0.23, "THJ1": -0.31, "THJ0": -0.60,
})
# Palm grasp site − handle site in the latch's frame while turning (same demos), metres.
PALM_ON_HANDLE = np.array([-0.012, -0.017, -0.021])
# Forearm roll (ARRz) minus latch angle while turning (same demos), radians.
ROLL_LAG_RAD = -0.17


# An offset of the hand from the handle, metres (the handle is a bar ~10 cm long).
_Offset = Annotated[float, Field(ge=-0.2, le=0.2)]


class DoorSyntheticConfig(DemonstratorConfig):
    """door's synthetic demonstrator: relocate's imperfections, door's phases."""

    reach_s: _Duration = 0.4
    """Mean duration of the reach from the start pose to above the handle, seconds."""
    descend_s: _Duration = 0.2
    """Mean duration of the descent onto the handle, seconds (hand on it within ~0.7 s)."""
    close_s: _Duration = 0.15
    """Mean duration of the hand's closing on the handle, seconds."""
    turn_delay_s: _Pause = 0.05
    """Mean pause between the hand closed and the turn, seconds."""
    turn_s: _Duration = 0.25
    """Mean duration of turning the latch, seconds."""
    latch_turn_rad: float = Field(1.7, ge=0.0, le=1.8)
    """How far the demonstrator turns the latch (its range ends at 1.8), radians."""
    pull_delay_s: _Pause = 0.05
    """Mean pause between the latch turned and the pull, seconds."""
    pull_s: _Duration = 0.45
    """Mean duration of pulling the door open along its arc to `open_rad`, seconds (the
    hand lets go `release_frac` of the way through). The arm's reach ends (base yaw at its
    ±0.75 limit) near 1.05–1.25 rad for most door placements: the rest comes from the door's
    swing (the DAPG humans pull 0.5 → 1.35 rad in 0.2–0.3 s); a quicker pull here lost the
    handle more often than it swung the door."""
    open_rad: float = Field(1.57, ge=0.0, le=1.57)
    """How far the demonstrator means to swing the door (its range's end; success ≥ 1.35)."""
    release_frac: float = Field(0.5, ge=0.0, le=1.0)
    """When in the pull the hand lets go of the handle, as a fraction of `pull_s` (1: it
    holds on to the end and the door stops where the arm's reach ends); on the benchmark's
    first 20 scenes 0.5 gave 10 successes without PSO; with faster reach and turn phases
    0.45 / 0.5 / 0.55 gave 8 / 7 / 9, and 0.3 none of 10 (the door not yet moving fast
    enough to swing on)."""
    release_s: _Duration = 0.08
    """Duration of the hand's opening when it lets go, seconds (its timing varies with
    the pull's)."""
    retract_m: float = Field(0.3, ge=0.0, le=0.8)
    """How far the forearm slides back (ARTz) after letting go, metres: held where it let
    go, the hand stops the swinging door (it came back from 1.1 to 0.8 rad)."""
    retract_s: _Duration = 0.2
    """Duration of drawing the arm back, seconds."""
    # Bounded by the latch's range: the forearm cannot give back more roll than it turned.
    unroll_rad: float = Field(0.0, ge=0.0, le=1.8)
    """How much of the forearm's roll the demonstrator gives back while pulling (the DAPG
    human demos: ARRz from about 1.6 to 1.1–1.3 rad as the door swings), radians; 0 by
    default: giving back 0.4 rad left the door 0.1–0.2 rad less open."""
    hover_m: tuple[_Offset, _Offset] = (-0.03, 0.05)
    """Where the descent starts relative to the grasp: (forward, up), metres (in front of and
    above the bar: the hand comes down over the lever)."""


@dataclass(frozen=True)
class DoorPlan:
    """What the demonstrator means to do in one door episode (seconds, radians)."""

    door_pos: np.ndarray  # (3,) where it believes the door frame is
    times: tuple[float, ...]  # hover, on handle, turn start, turn end, pull start, pull end
    release: tuple[float, float, float]  # lets go at, hand open at, arm drawn back at
    closure_times: tuple[float, float, float]  # pre-shape until, close start, close end
    preshape: np.ndarray  # (22,) finger joints while reaching
    grasp: np.ndarray  # (22,) finger joints on the handle (HANDLE_POSTURE + margin · SQUEEZE)
    margins_mm: np.ndarray  # (5,) closure past visual contact per finger
    latch: float  # latch angle it turns to
    hinge: float  # door angle it pulls to
    hover: np.ndarray  # (6,) base joints above the handle
    # (base joints (6,), finger joints (22,)) the moment it lets go: where the release starts
    # (computed once; None only while the plan is being built).
    let_go_intent: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def duration(self) -> float:
        return self.times[-1]


class DoorDemonstrator(TrackedDemonstrator):
    """A person with a hand of their own who opens the door in front of a tracker."""

    task_name = "door"
    config_class = DoorSyntheticConfig
    touch_posture = HANDLE_POSTURE
    squeeze = SQUEEZE

    def __init__(self, task: Task, *, config: DoorSyntheticConfig | None = None, seed: int = 0,
                 workspace: WorkspaceMapping | None = None) -> None:
        super().__init__(task, config=config, seed=seed, workspace=workspace)
        # Its own copy of the door to imagine the handle's path with.
        self._model = task.new_model(sensors=False)
        self._data = mujoco.MjData(self._model)
        m = self._model
        self._frame = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "frame")
        self._latch_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "latch")
        self._handle = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "S_handle")
        joint = lambda n: m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]  # noqa: E731
        self._latch_q, self._hinge_q = joint("latch"), joint("door_hinge")
        self._data.qpos[:] = m.qpos0
        mujoco.mj_kinematics(m, self._data)
        site = self._data.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, C.GRASP_SITE)]
        self._palm_local = self.base.R0.T @ (site - self.base.p0)  # forearm frame

    # ------------------------------------------------------------------ the door
    def handle_pose(self, door_pos: np.ndarray, latch: float, hinge: float
                    ) -> tuple[np.ndarray, np.ndarray]:
        """(handle site position (3,), latch frame (3, 3)) with the door at `door_pos`."""
        self._model.body_pos[self._frame] = door_pos
        self._data.qpos[self._latch_q] = latch
        self._data.qpos[self._hinge_q] = hinge
        mujoco.mj_kinematics(self._model, self._data)
        return (self._data.site_xpos[self._handle].copy(),
                self._data.xmat[self._latch_body].reshape(3, 3).copy())

    def base_for_palm(self, palm: np.ndarray, roll: float, q0: np.ndarray | None = None
                      ) -> np.ndarray:
        """Base joints (6,) putting the palm's grasp site at `palm` with the forearm rolled by
        `roll` (ARRz): ARTz, ARRx, ARRy by Gauss-Newton, clamped to their ranges."""
        q = np.zeros(6) if q0 is None else q0.copy()
        q[5] = roll
        cols = (2, 3, 4)

        def where(qq: np.ndarray) -> np.ndarray:
            return (self.base.p0 + self.base.R0 @ qq[:3]
                    + self.base.R0 @ rot_xyz(qq[3:]) @ self._palm_local)

        for _ in range(6):
            error = where(q) - palm
            if float(np.max(np.abs(error))) < 1e-5:
                break
            jac = np.empty((3, 3))
            for k, c in enumerate(cols):
                step = q.copy()
                step[c] += 1e-6
                jac[:, k] = (where(step) - where(q)) / 1e-6
            q[list(cols)] -= np.linalg.lstsq(jac, error, rcond=None)[0]
            # Projected: beyond the arm's reach (the door swung wide) the nearest pose the
            # base ranges allow, as a person's arm stops where it can go no further.
            q = np.clip(q, self.base.lower, self.base.upper)
        return q

    def pose_at(self, plan: DoorPlan, latch: float, hinge: float,
                lift: tuple[float, float] = (0.0, 0.0), q0: np.ndarray | None = None
                ) -> np.ndarray:
        """Base joints holding the handle at (latch, hinge), the palm moved `lift` (forward,
        up) in world off the grasp; the roll given back in proportion to the swing."""
        handle, frame = self.handle_pose(plan.door_pos, latch, hinge)
        palm = handle + frame @ PALM_ON_HANDLE + np.array([0.0, lift[0], lift[1]])
        unroll = self.config.unroll_rad * hinge / max(plan.hinge, 1e-6)
        return self.base_for_palm(palm, latch + ROLL_LAG_RAD - unroll, q0)

    # ------------------------------------------------------------------ planning
    def plan(self, init_state: dict[str, np.ndarray], rng: np.random.Generator) -> DoorPlan:
        """The episode as this demonstrator intends it (with its misjudgements and jitter)."""
        cfg = self.config
        door_pos = (np.asarray(init_state["door_body_pos"], dtype=float)
                    + rng.normal(0.0, cfg.perception_error_m, 3))

        def dur(mean: float) -> float:
            return float(mean * np.clip(rng.normal(1.0, cfg.duration_jitter), 0.6, 1.4))

        t_hover = dur(cfg.reach_s)
        t_grasp = t_hover + dur(cfg.descend_s)
        close_start = t_grasp + float(rng.normal(0.0, cfg.closure_timing_jitter_s))
        close_end = close_start + dur(cfg.close_s)
        turn0 = max(close_end, t_grasp) + dur(cfg.turn_delay_s)
        turn1 = turn0 + dur(cfg.turn_s)
        pull0 = turn1 + dur(cfg.pull_delay_s)
        pull1 = pull0 + dur(cfg.pull_s)
        margins = (rng.normal(cfg.closure_margin_mean_mm, cfg.closure_margin_std_mm)
                   + rng.normal(0.0, cfg.finger_margin_std_mm, 5))
        # The release's timing varies with the pull's (no draws of its own).
        let_go = pull0 + cfg.release_frac * (pull1 - pull0)
        release = (let_go, let_go + cfg.release_s, let_go + cfg.retract_s)
        plan = DoorPlan(door_pos=door_pos, times=(t_hover, t_grasp, turn0, turn1, pull0, pull1),
                        release=release,
                        closure_times=(t_hover, close_start, close_end),
                        preshape=self.posture(0.5), grasp=self.posture(1.0, margins),
                        margins_mm=margins, latch=cfg.latch_turn_rad, hinge=cfg.open_rad,
                        hover=np.zeros(6))
        plan = replace(plan, hover=self.pose_at(plan, 0.0, 0.0, cfg.hover_m))
        return replace(plan, let_go_intent=self._holding(plan, let_go))

    def intent(self, plan: DoorPlan, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(base joints placing the hand, finger joints) the demonstrator means at time t."""
        let_go, opened, retracted = plan.release
        if t > let_go:
            # Let go: the hand opens fully and the forearm slides back from where it let go.
            pose, fingers = plan.let_go_intent
            pose = pose.copy()
            s = float(_min_jerk((t - let_go) / max(retracted - let_go, 1e-6)))
            pose[2] = max(float(self.base.lower[2]), pose[2] - s * self.config.retract_m)
            s = float(_min_jerk((t - let_go) / max(opened - let_go, 1e-6)))
            return pose, fingers + s * (self._q_open - fingers)
        return self._holding(plan, t)

    def _holding(self, plan: DoorPlan, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The intent as if the hand held on: reach, grasp, turn, pull along the arc."""
        t_hover, t_grasp, turn0, turn1, pull0, pull1 = plan.times
        if t < t_hover:
            pose = _min_jerk(t / max(t_hover, 1e-6)) * plan.hover
        else:
            hinge = plan.hinge * (float(_min_jerk((t - pull0) / max(pull1 - pull0, 1e-6)))
                                  if t > pull0 else 0.0)
            latch = plan.latch * float(_min_jerk((t - turn0) / max(turn1 - turn0, 1e-6)))
            on_handle = self.pose_at(plan, latch, hinge, q0=plan.hover)
            if t < t_grasp:
                s = float(_min_jerk((t - t_hover) / max(t_grasp - t_hover, 1e-6)))
                pose = plan.hover + s * (on_handle - plan.hover)
            else:
                pose = on_handle
        return pose, self.fingers_at(plan.closure_times, plan.preshape, plan.grasp, t)
