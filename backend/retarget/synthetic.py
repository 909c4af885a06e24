"""A synthetic human demonstrator for relocate: keypoint streams for tests and benchmarks.

It plays the part of a person in front of a single hand tracker (thesis 2.3). Per
demonstrator: a hand of its own size (0.9–1.15 × the Adroit hand) and proportions (each bone
±4 %). Per episode it looks at the scene (the initial state: where the ball and the target
are, misjudged by `perception_error_m` as anyone judging depth on a screen would) and
performs reach → pre-shape → close → lift → carry to the target → hold, with minimum-jerk
motions whose durations and closing moment jitter from episode to episode. It has learnt how
the studio maps its hand (it places the hand where the robot holds a ball, as the DAPG
expert does, and plans poses the base can reach).

Like a person without haptic feedback it closes the hand until the fingers *look* like they
touch the ball: its grasp is the visual-contact posture (`TOUCH_POSTURE`) with each
fingertip closed a noisy margin further or short of it (millimetres; on average slightly
short: fingers look in contact a little before they are). Whether that grasp holds under the
Adroit's weak finger servos is left to physics. The tracker adds white noise (`noise_mm`),
slowly varying finger errors under self-occlusion that grow as the hand closes
(`occlusion_error_mm`, an Ornstein-Uhlenbeck bias per landmark) and a latency (`latency_s`).
The defaults stand for a webcam/depth-camera pose estimator of the thesis's kind; none of
them is set to make grasps fail, and the benchmark reports them with its numbers.

Its keypoints are forward kinematics of its own hand, mapped into the tracker's frame with
the inverse of the workspace mapping; they then go through exactly the same path as a real
tracker's frames: validation, calibration, alignment, IK, control, PSO.

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Annotated, Any, Self

import mujoco
import numpy as np
from pydantic import Field, model_validator

from backend.core.settings_model import ConfigError, SettingsModel
from backend.retarget import keypoints as K
from backend.retarget.alignment import WorkspaceMapping, rot_xyz
from backend.retarget.ik import FINGER_JOINTS, HandKinematics
from backend.retarget.wrist_mount import hand_mount
from backend.sim import constants as C
from backend.sim.tasks import Task

_J = {name: i for i, name in enumerate(FINGER_JOINTS)}
# The bones of the Adroit hand whose length a body/site offset sets (see HandKinematics).
_BONES = ("ffmiddle", "ffdistal", "S_fftip", "mfmiddle", "mfdistal", "S_mftip",
          "rfmiddle", "rfdistal", "S_rftip", "lfmiddle", "lfdistal", "S_lftip",
          "thhub", "thdistal", "S_thtip", "ffknuckle", "mfknuckle", "rfknuckle", "lfmetacarpal")
_FINGER_LANDMARKS = [i for i in range(K.NUM_LANDMARKS) if i not in K.PALM_POINTS]
_PREFIX = {"thumb": "TH", "index": "FF", "middle": "MF", "ring": "RF", "pinky": "LF"}


def _posture(values: dict[str, float]) -> np.ndarray:
    q = np.zeros(len(FINGER_JOINTS))
    for name, value in values.items():
        q[_J[name]] = value
    return q


# Finger joints of a hand wrapped around the relocate ball, touching it: the holding posture
# of the released DAPG relocate policy (mean joint positions while it carries the ball,
# measured in this simulator). A person forming a grasp around a ball they only see takes a
# posture like it; how far past contact they then close is their (noisy) business.
TOUCH_POSTURE = _posture({
    "FFJ3": 0.24, "FFJ2": 0.62, "FFJ1": 0.71, "FFJ0": 0.94,
    "MFJ3": 0.07, "MFJ2": 0.38, "MFJ1": 0.78, "MFJ0": 0.77,
    "RFJ3": -0.22, "RFJ2": 0.31, "RFJ1": 0.91, "RFJ0": 1.04,
    "LFJ4": 0.34, "LFJ3": -0.41, "LFJ2": 0.67, "LFJ1": 1.12, "LFJ0": 1.11,
    "THJ4": 0.37, "THJ3": 1.00, "THJ2": 0.06, "THJ1": 0.00, "THJ0": -0.44,
})
# How much further the same policy commands its servos than where the fingers stop (its
# grip): the direction in which a hand closes past contact. Margins are measured along it in
# millimetres of fingertip travel (see `SyntheticDemonstrator.posture`).
SQUEEZE = _posture({
    "FFJ2": 0.17, "FFJ1": 0.19, "FFJ0": 0.22,
    "MFJ2": 0.37, "MFJ1": 0.17, "MFJ0": 0.05,
    "RFJ2": 0.12, "RFJ1": 0.12, "RFJ0": 0.02,
    "LFJ4": 0.31, "LFJ2": 0.04, "LFJ1": 0.40,
    "THJ4": 0.40, "THJ3": 0.15, "THJ2": 0.15, "THJ1": -0.28, "THJ0": -0.09,
})
# Where the held ball's centre sits relative to the grasp site, in the palm frame (z along
# the fingers): measured from the same policy's carries.
BALL_IN_PALM = np.array([0.0036, 0.0005, 0.033])


def open_posture() -> np.ndarray:
    """A relaxed open hand: fingers slightly bent and spread as for the grasp."""
    q = 0.1 * TOUCH_POSTURE
    for name in ("FFJ3", "MFJ3", "RFJ3", "LFJ3"):
        q[_J[name]] = 0.5 * TOUCH_POSTURE[_J[name]]
    q[_J["THJ4"]], q[_J["THJ3"]] = 0.2, 0.3
    return q


# A phase's mean duration, seconds: a motion takes some time (none would be a jump of the
# hand between two frames) and fits in a long episode.
_Duration = Annotated[float, Field(gt=0.0, le=10.0)]
# A pause between phases, seconds (none: the next phase starts at once).
_Pause = Annotated[float, Field(ge=0.0, le=10.0)]
# A closure margin or its spread, millimetres of fingertip travel (a ball is 70 mm across).
_MarginMm = Annotated[float, Field(ge=-50.0, le=50.0)]
_SpreadMm = Annotated[float, Field(ge=0.0, le=50.0)]
# A hand size relative to the Adroit hand (a child's to a large adult's and then some).
_HandSize = Annotated[float, Field(ge=0.5, le=2.0)]


class DemonstratorConfig(SettingsModel):
    """How imperfect a synthetic demonstrator is (every task's: tracker and person)."""

    noise_mm: float = Field(6.0, ge=0.0, le=100.0)
    """Tracking noise, std per coordinate per frame, millimetres (white)."""
    occlusion_error_mm: float = Field(8.0, ge=0.0, le=100.0)
    """Std of the pose estimator's slowly varying finger errors with the hand closed
    (self-occlusion, thesis 2.3), mm; it grows from a fifth of this for the open hand."""
    occlusion_time_s: float = Field(0.3, gt=0.0, le=100.0)
    """Correlation time of those errors, seconds."""
    latency_s: float = Field(0.08, ge=0.0, le=2.0)
    """Tracker + display latency: a frame shows the hand as it was this long ago."""
    hand_size_range: tuple[_HandSize, _HandSize] = (0.9, 1.15)
    """Demonstrator hand size relative to the Adroit hand (uniform between the two)."""
    bone_jitter: float = Field(0.04, ge=0.0, le=0.5)
    """Std of each bone's length factor (hand proportions; each factor kept in 0.85–1.15)."""
    perception_error_m: float = Field(0.01, ge=0.0, le=0.5)
    """Std of the misjudged ball and target positions, per axis, metres."""
    duration_jitter: float = Field(0.1, ge=0.0, le=1.0)
    """Relative std of each phase's duration (each kept in 0.6–1.4 × its mean)."""
    closure_timing_jitter_s: float = Field(0.08, ge=0.0, le=2.0)
    """Std of the moment the hand starts to close, seconds."""
    closure_margin_mean_mm: _MarginMm = -2.0
    """Mean fingertip closure past visual contact, mm (negative: stops short; on a screen
    fingers look in contact a little before they are)."""
    closure_margin_std_mm: _SpreadMm = 6.0
    """Std of the episode's closure error shared by all fingers, mm (no haptic feedback:
    nothing tells the demonstrator how firmly the ball is held)."""
    finger_margin_std_mm: _SpreadMm = 3.0
    """Std of each finger's own closure error on top of it, mm."""
    rate_hz: float = Field(100.0, gt=0.0, le=1000.0)
    """Tracker frame rate."""

    @model_validator(mode="after")
    def _hand_sizes_in_order(self) -> Self:
        low, high = self.hand_size_range
        if low > high:
            raise ConfigError(f"{type(self).__name__}.hand_size_range must be (smallest, "
                              f"largest), got {self.hand_size_range}", "hand_size_range")
        return self


class SyntheticConfig(DemonstratorConfig):
    """relocate's synthetic demonstrator: its imperfections and the phases of its motion."""

    reach_s: _Duration = 0.4
    """Mean duration of the reach from the start pose to above the ball, seconds."""
    descend_s: _Duration = 0.2
    """Mean duration of the descent from above the ball to the grasp pose, seconds."""
    close_s: _Duration = 0.15
    """Mean duration of the hand's closing, seconds."""
    lift_delay_s: _Pause = 0.08
    """Mean pause between the hand closed and the lift, seconds."""
    lift_s: _Duration = 0.15
    """Mean duration of the lift (5 cm straight up), seconds."""
    carry_s: _Duration = 0.5
    """Mean duration of the carry to the target, seconds; the hand then holds there."""
    lift_squeeze_mm: _MarginMm = 0.0
    """Extra fingertip closure a demonstrator adds as the lift starts, mm, on top of the
    episode's (noisy) margins: people raise their grip force in anticipation of an object's
    weight before lifting it (anticipatory grip-force scaling). 0 keeps the visual-contact
    grasp through the carry."""


def _min_jerk(s: np.ndarray | float) -> np.ndarray | float:
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def waypoint_pose(waypoints: tuple[tuple[float, np.ndarray], ...], t: float) -> np.ndarray:
    """The pose at time t on a path of (time, pose) waypoints, minimum-jerk between them."""
    for (t0, p0), (t1, p1) in itertools.pairwise(waypoints):
        if t < t1:
            s = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
            return p0 + _min_jerk(s) * (p1 - p0)
    return waypoints[-1][1]


@dataclass(frozen=True)
class EpisodePlan:
    """What the demonstrator means to do in one episode (world frame, seconds)."""

    waypoints: tuple[tuple[float, np.ndarray], ...]  # (time, base joints placing the hand)
    closure_times: tuple[float, float, float]  # pre-shape until, close start, close end
    preshape: np.ndarray  # (22,) finger joints while reaching
    grasp: np.ndarray  # (22,) finger joints the hand closes to (TOUCH + margin · SQUEEZE)
    margins_mm: np.ndarray  # (5,) closure past visual contact per finger (thumb, index…little)
    duration: float
    held: np.ndarray | None = None  # (22,) finger joints from the lift on (None: the grasp)
    lift_times: tuple[float, float] = (math.inf, math.inf)  # the lift's start and end


class TrackedDemonstrator:
    """A person with a hand of their own in front of a tracker (every task's part).

    Subclasses know their task: `plan(init_state, rng)` what the person means to do in an
    episode, `intent(plan, t)` the (base joints placing the hand, finger joints) meant at
    time t; `touch_posture`/`squeeze` the grasp they close (visual contact, the direction of
    closing past it). This class turns that into tracker frames with the imperfections of
    `DemonstratorConfig`, the same for every task.
    """

    task_name: str = "relocate"
    config_class: type[DemonstratorConfig] = DemonstratorConfig
    touch_posture: np.ndarray = TOUCH_POSTURE
    squeeze: np.ndarray = SQUEEZE

    def __init__(self, task: Task, *, config: DemonstratorConfig | None = None, seed: int = 0,
                 workspace: WorkspaceMapping | None = None) -> None:
        if task.name != self.task_name:
            raise ValueError(f"{type(self).__name__} demonstrates {self.task_name}, "
                             f"not {task.name!r}")
        self.task = task
        self.config = cfg = config or self.config_class()
        rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
        self.hand_size = float(rng.uniform(*cfg.hand_size_range))
        bone_scale = {name: float(np.clip(rng.normal(1.0, cfg.bone_jitter), 0.85, 1.15))
                      for name in _BONES}
        self.hand = HandKinematics(task, bone_scale)
        self.workspace = workspace or WorkspaceMapping()
        self.base = hand_mount(task.model)  # the arm's base, or pen's wrist
        self._q_open = open_posture()
        self._squeeze_per_m = self._squeeze_directions()

    def plan(self, init_state: dict[str, np.ndarray], rng: np.random.Generator) -> Any:
        """The episode as this demonstrator intends it (subclasses)."""
        raise NotImplementedError

    def intent(self, plan: Any, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(base joints (6,) placing the hand — or (8,) with the wrist, see `keypoints`; on
        pen's fixed mount the wrist joints (2,) —,
        finger joints (22,)) meant at time t."""
        raise NotImplementedError

    # ------------------------------------------------------------------ the hand
    def _squeeze_directions(self) -> np.ndarray:
        """(5, 22): per finger, the SQUEEZE joint motion that moves its tip by one metre."""
        robot = HandKinematics(self.task)  # the hand the demonstrator watches on screen
        rest = robot.landmarks(self.touch_posture)
        out = np.zeros((len(K.FINGERS), len(FINGER_JOINTS)))
        for row, (finger, chain) in enumerate(K.FINGERS.items()):
            joints = [i for i, name in enumerate(FINGER_JOINTS) if name.startswith(_PREFIX[finger])]
            direction = np.zeros(len(FINGER_JOINTS))
            direction[joints] = self.squeeze[joints]
            moved = robot.landmarks(self.touch_posture + 0.1 * direction)
            travel = float(np.linalg.norm(moved[chain[-1]] - rest[chain[-1]])) / 0.1
            out[row] = direction / max(travel, 1e-6)
        return out

    def posture(self, closure: float, margins_mm: np.ndarray | None = None) -> np.ndarray:
        """Finger joints: closure 0 open … 1 the grasp, the visual-contact posture with each
        fingertip closed `margins_mm` further (negative: stopping short of the ball)."""
        grasp = self.touch_posture.copy()
        if margins_mm is not None:
            grasp += (np.asarray(margins_mm) * 1e-3) @ self._squeeze_per_m
        q = self._q_open + closure * (grasp - self._q_open)
        return np.clip(q, self.hand.lower, self.hand.upper)

    def fingers_at(self, closure_times: tuple[float, float, float], preshape: np.ndarray,
                   grasp: np.ndarray, t: float) -> np.ndarray:
        """Finger joints at time t: from open to `preshape` by closure_times[0] (while
        reaching), then closing from it to `grasp` between closure_times[1] and [2]."""
        t_pre, c_start, c_end = closure_times
        if t < c_start:
            return self._q_open + _min_jerk(t / max(t_pre, 1e-6)) * (preshape - self._q_open)
        s = _min_jerk((t - c_start) / max(c_end - c_start, 1e-6))
        return preshape + s * (grasp - preshape)

    def keypoints(self, base_q: np.ndarray, fingers: np.ndarray) -> np.ndarray:
        """Tracker-frame keypoints (21, 3) of this demonstrator's hand in a pose: `base_q`
        the six base joints, or eight with WRJ1, WRJ0 after them for an arm whose wrist
        joins the base fit (hammer; backend.retarget.alignment)."""
        lm = self.hand.landmarks(fingers)
        wrist = lm[K.WRIST]
        lm = wrist + self.hand_size * (lm - wrist)  # the human hand is its own size
        world = self.base.transform_points(base_q[:6], lm, base_q[6:] if len(base_q) > 6
                                           else None)
        return self.workspace.to_tracker(world)

    def neutral_capture(self, frames: int = 30, *, seed: int = 0) -> np.ndarray:
        """A calibration capture: the open hand held still at the workspace origin, (T, 21, 3)."""
        rng = np.random.default_rng(np.random.SeedSequence([seed, 11]))
        still = self.keypoints(np.zeros(len(self.base.lower)), self.posture(0.0))
        noise = rng.normal(0.0, self.config.noise_mm * 1e-3, (frames, *still.shape))
        return still[None] + noise

    # ------------------------------------------------------------------ frames
    def episode(self, init_state: dict[str, np.ndarray], *, steps: int, seed: int = 0
                ) -> list[K.KeypointFrame]:
        """`steps` tracker frames of one demonstration from `init_state`."""
        cfg = self.config
        rng = np.random.default_rng(np.random.SeedSequence([seed, 13]))
        plan = self.plan(init_state, rng)
        frames = []
        drift = rng.normal(0.0, 1.0, (len(_FINGER_LANDMARKS), 3))
        for k in range(steps):
            t = k / cfg.rate_hz
            base_q, fingers = self.intent(plan, max(0.0, t - cfg.latency_s))
            kp = self.keypoints(base_q, fingers)
            if cfg.occlusion_error_mm > 0:
                # Ornstein-Uhlenbeck bias per finger landmark: an estimator's error under
                # self-occlusion persists for a while and grows as the fingers curl in.
                a = math.exp(-1.0 / (cfg.rate_hz * cfg.occlusion_time_s))
                drift = a * drift + math.sqrt(1.0 - a * a) * rng.normal(0.0, 1.0, drift.shape)
                closed = float(np.clip(np.mean(np.abs(fingers - self._q_open))
                                       / np.mean(np.abs(self.touch_posture - self._q_open)),
                                       0, 1))
                scale = cfg.occlusion_error_mm * 1e-3 * (0.2 + 0.8 * closed)
                kp = kp.copy()
                kp[_FINGER_LANDMARKS] += scale * drift
            if cfg.noise_mm > 0:
                kp = kp + rng.normal(0.0, cfg.noise_mm * 1e-3, kp.shape)
            frames.append(K.KeypointFrame(keypoints=kp, t=t))
        return frames


class SyntheticDemonstrator(TrackedDemonstrator):
    """A person with a hand of their own who demonstrates relocate in front of a tracker."""

    task_name = "relocate"
    config_class = SyntheticConfig

    def __init__(self, task: Task, *, config: SyntheticConfig | None = None, seed: int = 0,
                 workspace: WorkspaceMapping | None = None) -> None:
        super().__init__(task, config=config, seed=seed, workspace=workspace)
        model = task.model
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        site = data.site_xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, C.GRASP_SITE)]
        palm = data.xmat[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "palm")]
        # Where a held ball's centre sits, in the forearm frame (wrist straight).
        held = site + palm.reshape(3, 3) @ BALL_IN_PALM
        self._ball_local = self.base.R0.T @ (held - self.base.p0)
        self.ball_radius = 0.035

    # ------------------------------------------------------------------ planning
    def base_for_ball(self, ball: np.ndarray, pitch_pref: float = 0.28) -> np.ndarray:
        """Base joints that put the hand where it holds a ball centred at `ball`, palm down,
        pitched as close to `pitch_pref` as the base ranges allow (how a practised
        demonstrator holds the hand)."""
        pitches = np.linspace(-0.2, 0.75, 96)
        best, best_cost = None, np.inf
        for pitch in pitches:
            rot = rot_xyz(np.array([pitch, 0.0, 0.0]))
            slides = self.base.R0.T @ (ball - self.base.p0) - rot @ self._ball_local
            q = np.concatenate([slides, [pitch, 0.0, 0.0]])
            clamped = np.clip(q, self.base.lower, self.base.upper)
            cost = 1e4 * float(np.sum((clamped - q) ** 2)) + (pitch - pitch_pref) ** 2
            if cost < best_cost:
                best, best_cost = clamped, cost
        assert best is not None
        return best

    def plan(self, init_state: dict[str, np.ndarray], rng: np.random.Generator) -> EpisodePlan:
        """The episode as this demonstrator intends it (with its misjudgements and jitter)."""
        cfg = self.config
        sigma = cfg.perception_error_m
        ball = np.asarray(init_state["obj_pos"], dtype=float) + rng.normal(0.0, sigma, 3)
        target = np.asarray(init_state["target_pos"], dtype=float) + rng.normal(0.0, sigma, 3)
        ball[2] = max(ball[2], self.ball_radius)

        def dur(mean: float) -> float:
            return float(mean * np.clip(rng.normal(1.0, cfg.duration_jitter), 0.6, 1.4))

        hover = ball + np.array([0.0, 0.0, 0.06])
        grasp = ball
        t_hover = dur(cfg.reach_s)
        t_grasp = t_hover + dur(cfg.descend_s)
        close_start = t_grasp + float(rng.normal(0.0, cfg.closure_timing_jitter_s))
        close_end = close_start + dur(cfg.close_s)
        lift = max(close_end, t_grasp) + dur(cfg.lift_delay_s)
        lifted = grasp + np.array([0.0, 0.0, 0.05])
        t_lifted = lift + dur(cfg.lift_s)
        t_target = t_lifted + dur(cfg.carry_s)
        margins = (rng.normal(cfg.closure_margin_mean_mm, cfg.closure_margin_std_mm)
                   + rng.normal(0.0, cfg.finger_margin_std_mm, len(K.FINGERS)))
        # The demonstrator starts where the studio shows the hand (base at zero) and plans
        # each waypoint as a hand pose the base can reach.
        poses = [np.zeros(6)]
        for point in (hover, grasp, grasp, lifted, target):
            poses.append(self.base_for_ball(point, pitch_pref=float(poses[-1][3]) or 0.28))
        times = (0.0, t_hover, t_grasp, lift, t_lifted, t_target)
        waypoints = tuple(zip(times, poses, strict=True))
        held = None
        if cfg.lift_squeeze_mm:
            held = self.posture(1.0, margins + cfg.lift_squeeze_mm)
        return EpisodePlan(waypoints=waypoints,
                           closure_times=(t_hover, close_start, close_end),
                           preshape=self.posture(0.5), grasp=self.posture(1.0, margins),
                           margins_mm=margins, duration=t_target, held=held,
                           lift_times=(lift, t_lifted))

    def intent(self, plan: EpisodePlan, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(base joints placing the hand, finger joints) the demonstrator means at time t."""
        pose = waypoint_pose(plan.waypoints, t)
        fingers = self.fingers_at(plan.closure_times, plan.preshape, plan.grasp, t)
        if t >= plan.closure_times[1]:
            lift, lifted = plan.lift_times
            if plan.held is not None and t > lift:
                s = _min_jerk((t - lift) / max(lifted - lift, 1e-6))
                fingers = fingers + s * (plan.held - plan.grasp)
        return pose, fingers
