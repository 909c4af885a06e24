"""A synthetic human demonstrator for hammer: keypoint streams for tests and benchmarks.

The same person as relocate's and door's (backend.retarget.synthetic: a hand of its own size
and proportions, tracking noise, self-occlusion errors, latency, misjudged positions, phase
and closure-timing jitter, closing without haptic feedback by a noisy margin past visual
contact), doing what a hammer demonstration does: reach over the hammer lying on the table,
close the hand on its handle, lift it and draw it back beside the nail, swing the head
through the nail (the swing mostly the wrist's, as a person's), draw back and strike again,
and hold the head at the board. Its frames go through exactly the tracker path of relocate's
(`TrackedDemonstrator.episode`): validation, calibration, alignment, IK, control, PSO.

There are no DAPG human hammer demos in the shared data; what it has measured comes from 20
rollouts of the released DAPG hammer policy (data/dapg/policies/hammer-v0.pickle, mean
action, scene seed 0, all 20 successful), in this simulator: the finger posture of a hand
holding the hammer (`HAMMER_POSTURE`, their mean finger joints from lift-off to impact) and
as it arrives at the handle (`APPROACH_POSTURE`), how the palm comes onto the handle lying on
the table (`REACH_PATH`: from behind and above, wrist bent) and how it strikes: the
shoulder's yaw (ARRy) at its −0.3 limit, the head carried into the nail by the wrist (WRJ0
−0.1 → −0.45), the shoulder's pitch (ARRx) following the board's height (`STRIKE_PITCH`).
Where the hammer hangs in its hand once lifted (`HAMMER_IN_PALM`, which it aims the swing
with) it knows from its own grasps, as a person who has used the studio would.

It reaches above the handle, brings the palm down onto it (`press_m` lower than the policy's
hand: a person presses a hand onto a tool lying on a table), closes the hand, lifts the
hammer and draws the striking face back `draw_back_m` before the nail's head, swings it
`follow_through_m` past it, draws back and swings again (`strikes`), and holds.

Arm: hammer's shoulder only pitches and yaws (ARRx, ARRy) at a fixed point, so the hand's
orientation is the wrist's (WRJ1, WRJ0; the retargeter fits them from the tracked palm,
backend.retarget.alignment). The demonstrator's poses are eight-vectors: the six base
joints (four held at 0) and the two wrist joints. It plans them with its own copy of the
scene: for the strike, the joints that put the hammer's striking face (the `tool` site) at a
point, with the hammer held as measured, nearest a posture like the policy's.

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np
from pydantic import Field

from backend.retarget.alignment import WorkspaceMapping
from backend.retarget.synthetic import (
    SQUEEZE,
    DemonstratorConfig,
    TrackedDemonstrator,
    _Duration,
    _Pause,
    _posture,
    waypoint_pose,
)
from backend.sim.tasks import Task

# Mean finger joints of the DAPG hammer policy holding the hammer (lift-off to impact).
HAMMER_POSTURE = _posture({
    "FFJ3": -0.04, "FFJ2": 0.96, "FFJ1": 0.60, "FFJ0": 0.82,
    "MFJ3": 0.03, "MFJ2": 1.12, "MFJ1": 0.68, "MFJ0": 0.92,
    "RFJ3": -0.16, "RFJ2": 0.83, "RFJ1": 0.95, "RFJ0": 1.20,
    "LFJ4": 0.01, "LFJ3": -0.30, "LFJ2": 1.00, "LFJ1": 0.93, "LFJ0": 1.06,
    "THJ4": 0.21, "THJ3": 1.27, "THJ2": 0.23, "THJ1": -0.23, "THJ0": -0.59,
})
# Mean finger joints of the same policy as its hand arrives at the handle (8 control steps
# before the hammer leaves the table): fingers curled to pass either side of the handle lying
# on the table, the thumb under the palm. The demonstrator shapes its hand like this while
# it reaches.
APPROACH_POSTURE = _posture({
    "FFJ3": 0.03, "FFJ2": 0.63, "FFJ1": 0.32, "FFJ0": 0.28,
    "MFJ3": 0.04, "MFJ2": 0.37, "MFJ1": 0.32, "MFJ0": 0.44,
    "RFJ3": -0.10, "RFJ2": 0.50, "RFJ1": 0.60, "RFJ0": 0.58,
    "LFJ4": 0.08, "LFJ3": -0.28, "LFJ2": 0.43, "LFJ1": 0.48, "LFJ0": 0.39,
    "THJ4": -0.07, "THJ3": 0.91, "THJ2": 0.20, "THJ1": -0.31, "THJ0": -0.26,
})
# The hammer (its body origin, the handle's centre) in the palm body's frame while held:
# position (m) and rotation (the mean, orthonormalised). Measured on this demonstrator's own
# grasps through the tracker path with PSO (24 episodes of other demonstrators and scenes
# than the benchmark's: demonstrator seeds 100–109, scene seed 1; the 18 that had lifted
# the hammer at the end of the lift; std 1.5–2 cm, 0.16 rad): the policy's hold
# (0.019, −0.046, 0.080), tilted 0.3 rad more, put the swing 3–5 cm under the nail. A
# person aims a hammer as it hangs in their hand, not as someone else holds it.
HAMMER_IN_PALM = (np.array([0.0203, -0.0718, 0.0723]),
                  np.array([[-0.9889, 0.0386, 0.1438],
                            [0.0344, 0.9989, -0.0315],
                            [-0.1448, -0.0262, -0.9891]]))
# How the same policy's hand comes onto the handle lying on the table: the palm's grasp site
# relative to the hammer's origin (world, m) and the wrist (WRJ1, WRJ0, rad), 12, 10 and 6
# control steps before the hammer leaves the table (mean of the 20 rollouts; positions vary
# by 2–5 mm between them): above and behind the handle, down behind it with the wrist bent
# (the fingers come over the handle), then forward onto it as the fingers close.
REACH_PATH = ((np.array([0.005, -0.036, 0.036]), np.array([0.027, 0.386])),
              (np.array([0.007, -0.040, 0.022]), np.array([0.063, 0.368])),
              (np.array([0.005, -0.030, 0.015]), np.array([0.097, 0.170])))
# The shoulder's pitch at impact against the board's height (same rollouts: −0.076 at
# 0.241 m … 0.039 at 0.103 m): ARRx ≈ a + b · board z.
STRIKE_PITCH = (0.129, -0.85)
# The nail is driven along world +x (the board faces −x); its head is the `S_target` site.
NAIL_AXIS = np.array([1.0, 0.0, 0.0])
# Indices of the arm's joints in the demonstrator's eight-vector pose.
_ARM = np.array([3, 4, 6, 7])


class HammerSyntheticConfig(DemonstratorConfig):
    """hammer's synthetic demonstrator: relocate's imperfections, hammer's phases."""

    reach_s: _Duration = 0.35
    """Mean duration of the reach from the start pose to above the handle, seconds."""
    descend_s: _Duration = 0.2
    """Mean duration of the descent onto the handle, seconds."""
    close_s: _Duration = 0.15
    """Mean duration of the hand's closing on the handle, seconds."""
    lift_delay_s: _Pause = 0.08
    """Mean pause between the hand closed and the lift, seconds."""
    lift_s: _Duration = 0.35
    """Mean duration of lifting the hammer and drawing it back beside the nail, seconds."""
    strike_s: _Duration = 0.15
    """Mean duration of one swing from the draw-back through the nail, seconds (the head
    reaches about 1 m/s)."""
    recover_s: _Duration = 0.2
    """Mean duration of drawing the hammer back for the next strike, seconds."""
    strikes: int = Field(2, ge=1, le=20)
    """How many times it strikes (it cannot feel whether the nail is in: it strikes again)."""
    draw_back_m: float = Field(0.06, ge=0.0, le=0.3)
    """How far before the nail's head the striking face is drawn back, metres."""
    follow_through_m: float = Field(0.13, ge=0.0, le=0.3)
    """How far past the nail's head it swings the face (the nail goes in 0.081–0.09 m for
    success), metres."""
    press_m: float = Field(0.01, ge=-0.05, le=0.05)
    """How much lower than the policy's hand the demonstrator presses its palm onto the
    handle as it closes, metres (the table stops a hand that goes too far)."""
    seat_first: bool = True
    """Bring the palm onto the handle before closing (else, as the policy, while closing:
    under the tracker's noise the fingers then landed on top of the handle more often; 10
    episodes with PSO: 3 lifted and drove the nail seated first, 1 closing on the way)."""
    # From just above the handle (3.6 cm − 3 cm) up to well above it.
    hover_m: float = Field(0.03, ge=-0.03, le=0.3)
    """How much higher than the policy's hand (3.6 cm above the handle) the descent starts,
    metres."""


@dataclass(frozen=True)
class HammerPlan:
    """What the demonstrator means to do in one hammer episode (seconds, joints)."""

    waypoints: tuple[tuple[float, np.ndarray], ...]  # (time, (8,) base + wrist joints)
    closure_times: tuple[float, float, float]  # pre-shape until, close start, close end
    preshape: np.ndarray  # (22,) finger joints while reaching
    grasp: np.ndarray  # (22,) finger joints on the handle (HAMMER_POSTURE + margin · SQUEEZE)
    margins_mm: np.ndarray  # (5,) closure past visual contact per finger
    nail: np.ndarray  # (3,) where it believes the nail's head is

    @property
    def duration(self) -> float:
        return self.waypoints[-1][0]


class HammerDemonstrator(TrackedDemonstrator):
    """A person with a hand of their own who drives the nail in front of a tracker."""

    task_name = "hammer"
    config_class = HammerSyntheticConfig
    touch_posture = HAMMER_POSTURE
    squeeze = SQUEEZE

    def __init__(self, task: Task, *, config: HammerSyntheticConfig | None = None,
                 seed: int = 0, workspace: WorkspaceMapping | None = None) -> None:
        super().__init__(task, config=config, seed=seed, workspace=workspace)
        if self.base.wrist is None:
            raise ValueError(f"task {task.name!r}: the hammer demonstrator needs an arm whose "
                             "wrist joins the base fit")
        # Its own copy of the scene to imagine the hand and the hammer with.
        self._model = m = task.new_model(sensors=False)
        self._data = mujoco.MjData(m)
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
               for n in ("ARRx", "ARRy", "WRJ1", "WRJ0")]
        self._arm_q = m.jnt_qposadr[ids].copy()
        self._lower, self._upper = m.jnt_range[ids, 0].copy(), m.jnt_range[ids, 1].copy()
        self._palm = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "palm")
        self._grasp_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "S_grasp")
        self._board = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "nail_board")
        self._nail_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "S_target")
        self._object = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "Object")
        tool = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool")
        self._tool_local = m.site_pos[tool].copy()  # in the hammer's frame

    # ------------------------------------------------------------------ the scene
    def _set_arm(self, arm: np.ndarray) -> mujoco.MjData:
        d = self._data
        d.qpos[:] = self._model.qpos0
        d.qpos[self._arm_q] = arm
        mujoco.mj_kinematics(self._model, d)
        return d

    def grasp_site(self, arm: np.ndarray) -> np.ndarray:
        """The palm's grasp site (3,), world, with the arm's joints `arm` (ARRx, ARRy, WRJ1,
        WRJ0)."""
        return self._set_arm(arm).site_xpos[self._grasp_site].copy()

    def tool(self, arm: np.ndarray) -> np.ndarray:
        """Where the hammer's striking face (the `tool` site) is, world, with the arm's
        joints `arm` and the hammer held as measured (`HAMMER_IN_PALM`)."""
        d = self._set_arm(arm)
        rot = d.xmat[self._palm].reshape(3, 3)
        offset, hammer_rot = HAMMER_IN_PALM
        return d.xpos[self._palm] + rot @ (offset + hammer_rot @ self._tool_local)

    def nail_head(self, board_pos: np.ndarray) -> np.ndarray:
        """The nail's head (undriven) with the board at `board_pos`, world."""
        self._model.body_pos[self._board] = board_pos
        return self._set_arm(np.zeros(4)).site_xpos[self._nail_site].copy()

    def solve(self, where: Callable[[np.ndarray], np.ndarray], target: np.ndarray,
              reference: np.ndarray, *, free: tuple[int, ...] = (0, 1, 2, 3)) -> np.ndarray:
        """Arm joints (4,) that put `where(arm)` at `target`: the `free` ones (indices into
        ARRx, ARRy, WRJ1, WRJ0) moved from `reference` by Gauss-Newton within their ranges,
        regularised towards it (0.1 rad off the reference weighs as 1 mm off the target: a
        person reaches the point with the posture they are used to)."""
        arm = np.clip(np.asarray(reference, dtype=float), self._lower, self._upper)
        cols = list(free)
        per_m, per_rad = 1e3, 10.0  # units of error per metre off target, radian off posture
        eps = 1e-6
        for _ in range(30):
            here = where(arm)
            error = np.concatenate([(here - target) * per_m,
                                    (arm[cols] - reference[cols]) * per_rad])
            jac = np.zeros((3 + len(cols), len(cols)))
            for k, c in enumerate(cols):
                step = arm.copy()
                step[c] += eps
                jac[:3, k] = (where(step) - here) * per_m / eps
                jac[3 + k, k] = per_rad
            delta = np.linalg.lstsq(jac, -error, rcond=None)[0]
            arm[cols] = np.clip(arm[cols] + delta, self._lower[cols], self._upper[cols])
            if float(np.max(np.abs(delta))) < 1e-6:
                break
        return arm

    @staticmethod
    def pose(arm: np.ndarray) -> np.ndarray:
        """The eight-vector pose (six base joints, two wrist joints) of arm joints (4,)."""
        q = np.zeros(8)
        q[_ARM] = arm
        return q

    # ------------------------------------------------------------------ planning
    def plan(self, init_state: dict[str, np.ndarray], rng: np.random.Generator) -> HammerPlan:
        """The episode as this demonstrator intends it (with its misjudgements and jitter)."""
        cfg = self.config
        sigma = cfg.perception_error_m
        board = np.asarray(init_state["board_pos"], dtype=float) + rng.normal(0.0, sigma, 3)
        nail = self.nail_head(board)
        d = self._data
        d.qpos[:] = np.asarray(init_state["qpos"], dtype=float)
        mujoco.mj_kinematics(self._model, d)
        handle = d.xpos[self._object] + rng.normal(0.0, sigma, 3)

        def dur(mean: float) -> float:
            return float(mean * np.clip(rng.normal(1.0, cfg.duration_jitter), 0.6, 1.4))

        # Onto the handle along the policy's path, its wrist as the policy bends it: the
        # shoulder puts the palm where the demonstrator saw the handle.
        reach: list[np.ndarray] = []
        for k, (offset, wrist) in enumerate(REACH_PATH):
            lift = np.array([0.0, 0.0, cfg.hover_m if k == 0 else -cfg.press_m if k == 2
                             else 0.0])
            reference = np.concatenate([reach[-1][:2] if reach else [0.15, -0.03], wrist])
            reach.append(self.solve(self.grasp_site, handle + offset + lift, reference,
                                    free=(0, 1)))
        above, at, closed = reach
        pitch = STRIKE_PITCH[0] + STRIKE_PITCH[1] * float(board[2])
        # The policy's strike: shoulder yawed to its limit, the wrist swinging the head in.
        reference = np.array([pitch, self._lower[1], -0.03, -0.2])
        drawn = self.solve(self.tool, nail - cfg.draw_back_m * NAIL_AXIS, reference)
        through = self.solve(self.tool, nail + cfg.follow_through_m * NAIL_AXIS, drawn)
        t_hover = dur(cfg.reach_s)
        t_grasp = t_hover + dur(cfg.descend_s)
        close_start = t_grasp + float(rng.normal(0.0, cfg.closure_timing_jitter_s))
        close_end = close_start + dur(cfg.close_s)
        t = max(close_end, t_grasp) + dur(cfg.lift_delay_s)
        if cfg.seat_first:  # palm onto the handle, then the fingers round it
            t_at = t_hover + 0.6 * (t_grasp - t_hover)
            waypoints = [(0.0, np.zeros(4)), (t_hover, above), (t_at, at), (t_grasp, closed),
                         (t, closed)]
        else:  # as the policy: the hand comes forward onto the handle as the fingers close
            waypoints = [(0.0, np.zeros(4)), (t_hover, above), (t_grasp, at),
                         (max(close_end, t_grasp + 1e-3), closed), (t, closed)]
        t += dur(cfg.lift_s)
        waypoints.append((t, drawn))
        for strike in range(cfg.strikes):
            if strike:
                t += dur(cfg.recover_s)
                waypoints.append((t, drawn))
            t += dur(cfg.strike_s)
            waypoints.append((t, through))
        margins = (rng.normal(cfg.closure_margin_mean_mm, cfg.closure_margin_std_mm)
                   + rng.normal(0.0, cfg.finger_margin_std_mm, 5))
        return HammerPlan(waypoints=tuple((time, self.pose(arm)) for time, arm in waypoints),
                          closure_times=(t_hover, close_start, close_end),
                          preshape=np.clip(APPROACH_POSTURE, self.hand.lower, self.hand.upper),
                          grasp=self.posture(1.0, margins), margins_mm=margins, nail=nail)

    def intent(self, plan: HammerPlan, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(base + wrist joints (8,) placing the hand, finger joints) meant at time t."""
        pose = waypoint_pose(plan.waypoints, t)
        return pose, self.fingers_at(plan.closure_times, plan.preshape, plan.grasp, t)
