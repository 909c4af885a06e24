"""Particle swarm grasp refinement (thesis 3.3, appendix A.3) with pyswarms.

While the palm is within `activation_distance` of the object, each control step's joint
targets y (from base alignment + IK) are refined. A particle x is an offset of the targets
of the searched joints (those with a positive search radius: by default the 22 finger joints;
moving the arm to chase a one-step energy displaced the hand and lost more grasps than it
saved), normalised by the radius to [-1, 1]. Its energy is

    E(x) = w_pose · E_pose(x, y) + w_task · E_task(x, object)

E_pose: mean squared normalised deviation from the IK targets, plus (w_smooth) from the
previous step's refinement so that a correction persists rather than flickers.
E_task: measured by *simulating* the particle's action for one control step from the current
state (a fork of the session's simulation: gravity, contacts and the servos' sag included),
by the task's energy (backend.retarget.energies, chosen by backend.retarget.task_registry),
which also decides when PSO runs (its proximity rule, and for door a closure gate on the
tracked hand: `GraspPSO.active`). relocate's: fingers far from the
object surface (thumb double), missing contacts (thumb, fingers, palm: opposition is what
holds), grip force short of a firm grip, and the object moving relative to the palm (pushed
away, slipping, dropping); the grasp terms fade in as the palm arrives, so the swarm does not
close the hand on a ball it has not reached (`energies.GraspEnergy.components`). door's: the
same grip terms on the lever handle plus the latch turned and the door opened over the step
(`energies.DoorEnergy`).

The swarm is `pyswarms.single.GlobalBestPSO` in inertia form; the thesis's constriction-form
coefficients (c1 2.8, c2 1.3, χ from φ = 4.1) are w 0.7298, c1 2.044, c2 0.949; 16 particles,
5 iterations, ftol 5e-5 (pyswarms stops once an iteration improves the best energy by less,
relatively). Initial particles: the IK solution itself (particle 0), the previous step's
refinement (particle 1), the rest around the IK solution with a random amount of the hand's
closing synergy. `refine` returns the best particle ever evaluated, so it is never worse than
the seed. Initial velocities are drawn symmetric in ±velocity_clamp (pyswarms' default is
0…1, i.e. always positive); boundaries clip.

Particles are simulated on `threads` threads, the calling thread and a small pool (MuJoCo
releases the GIL in mj_step), each with its own simulation; a particle starts from the
session's state restored with mj_setState (taken once per swarm iteration), not from a copy
of the whole mjData, and its energy is scalar Python: per-particle overhead under the GIL is
what kept the second thread from paying off (evaluation 8.2 → 5.6 ms per 16 particles).

pyswarms is configured not to write `report.log` and not to touch the root logger, and runs
without its progress bar; its randomness comes from numpy's global generator, which is seeded
per call from this object's own generator and restored. That seed → optimise → restore is one
critical section for the whole process (`_GLOBAL_RNG`): studio sessions refine in threads of
their own, and without it one session's swarm drew from another's seeding. Each session's
refinement is thereby exactly what it is alone; sessions take turns for the ~20 ms of a
refine, which already keeps both cores busy with its particle threads.

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Self

import mujoco
import numpy as np
from pydantic import Field, model_validator

from backend.core.settings_model import SettingsModel
from backend.retarget.control import ControlMode, arm_actuators
from backend.retarget.energies.base import check_grasp_ramp
from backend.retarget.task_registry import make_energy
from backend.sim.env import Simulation
from backend.sim.tasks import Task

log = logging.getLogger(__name__)

#: Guards numpy's process-global generator, which pyswarms draws from (see the docstring).
_GLOBAL_RNG = threading.Lock()


#: Search radii, grasp-ramp distances: a swarm searches near the IK solution, not the room.
_Radius = Annotated[float, Field(ge=0.0, le=1.0)]


class PSOConfig(SettingsModel):
    """Settings of the PSO grasp refinement (stored with every demo recorded with it).

    The bounds also hold for what a studio session may ask for: a swarm of a million
    particles would take the server down, not help a demonstrator."""

    n_particles: int = Field(16, ge=2, le=256)
    """Swarm size (thesis: 16)."""
    iterations: int = Field(5, ge=1, le=100)
    """Optimisation steps per control step (thesis: 5)."""
    w: float = Field(0.7298, ge=0.0, le=2.0)
    """Inertia weight (constriction factor χ of the thesis's c1 2.8 / c2 1.3)."""
    c1: float = Field(2.044, ge=0.0, le=5.0)
    """Cognitive coefficient, χ · 2.8."""
    c2: float = Field(0.949, ge=0.0, le=5.0)
    """Social coefficient, χ · 1.3."""
    ftol: float = Field(5e-5, ge=0.0, le=1.0)
    """Stop early when the best energy improves by less than this (relative; thesis 5e-5)."""
    ftol_iter: int = Field(1, ge=1, le=100)
    """Iterations the ftol criterion must hold before stopping."""
    activation_distance: float = Field(0.075, ge=0.005, le=0.5)
    """PSO runs while ‖palm − object‖ is below this, metres (thesis: 0.075)."""
    radius_base_m: _Radius = 0.0
    """Search radius of the base slide targets, metres. 0 by default: moving the arm to
    chase a one-step energy displaced the hand and lost more grasps than it saved."""
    radius_base_rad: _Radius = 0.0
    """Search radius of the base rotation targets, radians (0: see radius_base_m; a
    hundredth of a radian moves the hand 5 mm)."""
    radius_wrist_rad: _Radius = 0.0
    """Search radius of the wrist targets, radians (0: see radius_base_m)."""
    radius_finger_rad: _Radius = 0.3
    """Search radius of the finger targets, radians."""
    grasp_ramp_m: tuple[_Radius, _Radius] = (0.06, 0.035)
    """Palm–object distances over which the grasp terms of E_task fade in (see
    `energies.GraspEnergy.components`)."""
    init_spread: float = Field(0.3, ge=0.0, le=10.0)
    """Std of the initial particles around the IK seed, in units of the radius."""
    synergy_range: tuple[Annotated[float, Field(ge=-10.0, le=10.0)],
                         Annotated[float, Field(ge=-10.0, le=10.0)]] = (-0.2, 0.8)
    """Initial particles are also moved along the hand's closing synergy by an amount drawn
    from this range (units of the radius): closing more or less is the likeliest fix."""
    velocity_clamp: float = Field(0.5, gt=0.0, le=10.0)
    """Particle speeds are clamped to ±this (units of the radius); initial speeds uniform in it."""
    w_pose: float = Field(0.15, ge=0.0, le=1000.0)
    """Weight of E_pose's first part: stay close to the IK targets (what was shown)."""
    w_smooth: float = Field(1.0, ge=0.0, le=1000.0)
    """Weight of E_pose's second part: stay close to the previous step's refinement, so a
    refinement persists instead of flickering from one random particle to the next."""
    w_task: float = Field(1.0, ge=0.0, le=1000.0)
    """Weight of E_task (secure grasp)."""
    w_gap: float = Field(1.0, ge=0.0, le=1000.0)
    """E_task: finger–surface gap term."""
    w_contact: float = Field(1.0, ge=0.0, le=1000.0)
    """E_task: missing-contact term."""
    w_force: float = Field(1.0, ge=0.0, le=1000.0)
    """E_task: grip-force term."""
    w_slip: float = Field(0.25, ge=0.0, le=1000.0)
    """E_task: object motion relative to the palm (push-away, slip)."""
    slip_speed_weight: float = Field(1.0, ge=0.0, le=1000.0)
    """Within the slip term, weight of the relative speed itself against its change."""
    gap_of: Literal["state", "targets"] = "state"
    """Finger gaps of E_task measured on the simulated hand after the step ("state") or on
    forward kinematics of the particle's joint targets ("targets"; fewer successes when
    measured: 15 vs 20 of 30 episodes)."""
    squeeze_depth_m: float = Field(0.01, ge=0.0, le=0.1)
    """How far inside the object surface a finger target may lie before it counts as
    over-squeezing (the position servos press with ≈ kp × the depth's joint angle)."""
    grip_force_n: float = Field(12.0, gt=0.0, le=1000.0)
    """Total hand–object normal force that counts as a firm grip, newtons (the ball weighs
    1.8 N; with friction 1 this holds it through the carry's accelerations with margin)."""
    threads: int = Field(2, ge=1, le=8)
    """Threads simulating particles, the calling thread included (one simulation each)."""
    seed: int | None = Field(None, ge=0, le=2**63 - 1)
    """Seed of the swarm's randomness (None: fresh entropy)."""
    pipeline_lag_steps: int = Field(0, ge=0, le=10)
    """0: the swarm refines each control step's joint targets before that step is simulated
    (the thesis; 25–40 PSO steps a second on a 2-core machine). k ≥ 1: pipelined — the swarm
    refines step t's targets in a background thread while the simulation goes on, and the
    refinement's finger offsets are applied from step t + k on. Offline (`dexstudio
    demonstrate`, benchmarks) exactly k steps later, so recordings stay reproducible; in the
    studio the newest finished refinement, however many steps it took, so the control loop
    keeps real time. Success uplift of k ≥ 1 against 0: not measured yet."""

    @model_validator(mode="after")
    def _ramp_fades_in(self) -> Self:
        # The same rule as the door and hammer energies' ramps: a ramp the wrong way round
        # would turn the grasp terms off near the ball.
        check_grasp_ramp(type(self).__name__, self.grasp_ramp_m)
        return self


@dataclass(frozen=True)
class PSOResult:
    """One refinement: the chosen action and what the swarm found."""

    action: np.ndarray  # (nu,) in [-1, 1]
    energy: float  # energy of `action` (≤ seed_energy)
    seed_energy: float  # energy of the IK action itself
    offset: np.ndarray  # (nu,) chosen joint-target offset, rad or m (0 = the IK targets)
    iterations: int  # iterations run (ftol may stop early)
    evaluations: int  # particles simulated


# The direction in which a hand closes, per Adroit actuator (6 base, 2 wrist, 22 fingers):
# flexion of every finger joint, the thumb rotating into opposition and flexing (its IP joint
# THJ0 flexes towards negative angles), abduction joints unchanged.
_CLOSING = {"FFJ2": 1, "FFJ1": 1, "FFJ0": 1, "MFJ2": 1, "MFJ1": 1, "MFJ0": 1,
            "RFJ2": 1, "RFJ1": 1, "RFJ0": 1, "LFJ4": 0.5, "LFJ2": 1, "LFJ1": 1, "LFJ0": 1,
            "THJ4": 1, "THJ3": 1, "THJ2": 0.5, "THJ0": -1}


# The four fingers' flexion joints (MCP, PIP, DIP): their mean target is how closed the tracked
# hand is (`GraspPSO.active`'s closure gate).
_FLEXION = ("FFJ2", "FFJ1", "FFJ0", "MFJ2", "MFJ1", "MFJ0", "RFJ2", "RFJ1", "RFJ0",
            "LFJ2", "LFJ1", "LFJ0")


def _actuated_joints(model: mujoco.MjModel) -> list[str | None]:
    """Per actuator, the name of the joint it drives (None: a tendon or other transmission,
    whose trnid is not a joint id)."""
    joint = mujoco.mjtTrn.mjTRN_JOINT
    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.actuator_trnid[a, 0])
            if model.actuator_trntype[a] == joint else None for a in range(model.nu)]


def flexion_actuators(model: mujoco.MjModel) -> np.ndarray:
    """Actuator indices of `_FLEXION`'s joints (those the model has)."""
    return np.array([a for a, n in enumerate(_actuated_joints(model)) if n in _FLEXION],
                    dtype=int)


def closing_synergy(model: mujoco.MjModel) -> np.ndarray:
    """(nu,) unit-free closing direction over the actuators (see `_CLOSING`)."""
    return np.array([_CLOSING.get(n or "", 0.0) for n in _actuated_joints(model)], dtype=float)


# ---------------------------------------------------------------------- pyswarms set-up
_LOG_CFG_LOCK = threading.Lock()
#: A logging config that changes nothing (incremental, no handlers). pyswarms' Reporter,
#: built by every optimiser and at import, reads the file named by $LOG_CFG; without one it
#: installs a root handler and opens ./report.log. The file ships with the package rather
#: than being written to a temporary one per process: worker processes end without running
#: atexit handlers, and each left its copy in /tmp.
QUIET_LOG_CONFIG = str(Path(__file__).with_name("pyswarms_logging.yaml"))


@contextlib.contextmanager
def _pyswarms_env() -> Iterator[None]:
    with _LOG_CFG_LOCK:
        previous = os.environ.get("LOG_CFG")
        os.environ["LOG_CFG"] = QUIET_LOG_CONFIG
        try:
            yield
        finally:
            if previous is None:
                os.environ.pop("LOG_CFG", None)
            else:
                os.environ["LOG_CFG"] = previous


def make_optimizer(dimensions: int, config: PSOConfig) -> Any:
    """A GlobalBestPSO over [-1, 1]^dimensions, quiet, with symmetric velocity clamp."""
    with _pyswarms_env():
        # Imported here, under the quiet config: pyswarms builds Reporters at import time.
        from pyswarms.single import GlobalBestPSO

        # pyswarms logs an info/debug line per optimize(): keep its loggers at WARNING.
        logging.getLogger("pyswarms").setLevel(logging.WARNING)
        bound = np.ones(dimensions)
        return GlobalBestPSO(
            n_particles=config.n_particles, dimensions=dimensions,
            options={"c1": config.c1, "c2": config.c2, "w": config.w},
            bounds=(-bound, bound), bh_strategy="nearest",
            velocity_clamp=(-config.velocity_clamp, config.velocity_clamp),
            ftol=config.ftol, ftol_iter=config.ftol_iter,
            init_pos=np.zeros((config.n_particles, dimensions)))


# ---------------------------------------------------------------------- the swarm
# Everything mj_step's result depends on (physics state, controls, applied forces, mocap,
# warm start): a particle restored from it steps exactly as a full mjData copy would.
_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


class _Worker:
    """One thread's simulation (a fork target) and kinematics scratch space."""

    def __init__(self, task: Task, control: ControlMode) -> None:
        self.sim = Simulation(task)
        control.configure(self.sim)
        self.kinematics = mujoco.MjData(self.sim.model)


class GraspPSO:
    """PSO refinement of one session's joint targets (one instance per retargeter).

    The swarm searches the joints whose search radius is positive (by default the 22 finger
    joints), in units of that radius, within [-1, 1].
    """

    def __init__(self, task: Task, sim: Simulation, control: ControlMode,
                 config: PSOConfig | None = None) -> None:
        self.config = cfg = config or PSOConfig()
        self.task = task
        self.control = control
        nu = sim.model.nu
        radius = np.full(nu, cfg.radius_finger_rad)
        slides, hinges, wrist = arm_actuators(sim.model)
        radius[slides], radius[hinges] = cfg.radius_base_m, cfg.radius_base_rad
        radius[wrist] = cfg.radius_wrist_rad
        self.searched = np.flatnonzero(radius > 0)
        if len(self.searched) == 0:
            raise ValueError("every PSO search radius is 0: nothing to optimise")
        self.radius = radius[self.searched]
        joints = sim.model.actuator_trnid[self.searched, 0]
        self._target_qpos = sim.model.jnt_qposadr[joints]
        self.energy = make_energy(task, sim.model, cfg)
        self.synergy = closing_synergy(sim.model)[self.searched]
        self._flexion = flexion_actuators(sim.model)
        self._workers = [_Worker(task, control)
                         for _ in range(min(cfg.threads, cfg.n_particles))]
        self._pool = (ThreadPoolExecutor(max_workers=len(self._workers) - 1,
                                         thread_name_prefix="pso")
                      if len(self._workers) > 1 else None)
        self._optimizer = make_optimizer(len(self.searched), cfg)
        self._rng = np.random.default_rng(cfg.seed)
        self._previous: np.ndarray | None = None
        # Pipelined refinement (pipeline_lag_steps > 0): a frozen copy of the simulation
        # that the background refinement reads while the session's own goes on stepping.
        self._background: ThreadPoolExecutor | None = None
        self._frozen: Simulation | None = None
        self._job: Any = None  # the refinement in flight (a Future), at most one
        self._job_step = 0
        self._step = 0
        self._latest: PSOResult | None = None
        if cfg.pipeline_lag_steps > 0:
            self._background = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pso-bg")
            self._frozen = Simulation(task)
            control.configure(self._frozen)

    @property
    def pipelined(self) -> bool:
        return self._background is not None

    # ------------------------------------------------------------------ API
    def active(self, sim: Simulation, q_target: np.ndarray | None = None) -> bool:
        """Whether the task's proximity rule lets PSO run (relocate: palm within
        `activation_distance` of the ball; door: palm at the handle).

        With the step's joint targets (`q_target`, actuator order) a task energy with a
        closure gate (`min_closure_rad` > 0: door's) also needs the tracked hand closed: the
        mean target of the four fingers' flexion joints at least that. An opening hand is
        letting go, and the swarm's grip terms would hold on to what it releases.
        """
        if not self.energy.active(sim.data):
            return False
        gate = self.energy.min_closure_rad
        if gate > 0.0 and q_target is not None and self._flexion.size:
            return float(np.mean(q_target[self._flexion])) >= gate
        return True

    def idle(self) -> None:
        """PSO not active this step: the previous best offset no longer applies."""
        self._drop_pipeline()
        self._previous = None

    def reset(self) -> None:
        self._drop_pipeline()
        self._previous = None

    def close(self) -> None:
        self._drop_pipeline()
        if self._background is not None:
            self._background.shutdown(wait=True)
            self._background = None
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def _drop_pipeline(self) -> None:
        # The frozen simulation is the job's until it ends, so the job is waited for, not
        # abandoned (one swarm, tens of milliseconds); its result no longer applies.
        if self._job is not None:
            self._job.result()
            self._job = None
        self._latest = None

    def pipeline_step(self, sim: Simulation, q_target: np.ndarray, action: np.ndarray, *,
                      realtime: bool) -> PSOResult | None:
        """One control step of pipelined refinement (pipeline_lag_steps ≥ 1): start refining
        this step's targets when no refinement is in flight, and return `action` with the
        newest finished refinement's finger offsets applied (None while there is none yet).

        `realtime` (the studio): take a refinement as soon as it has finished. Otherwise wait
        for it exactly pipeline_lag_steps steps after it started, so that what a step gets
        does not depend on the machine's speed."""
        assert self._background is not None and self._frozen is not None
        self._step += 1
        lag = self.config.pipeline_lag_steps
        job = self._job
        if job is not None and (job.done() if realtime else self._step - self._job_step >= lag):
            self._latest = job.result()  # a failed refinement raises here, in the caller
            self._previous = self._latest.offset[self.searched] / self.radius
            self._job = None
        if self._job is None:
            frozen = self._frozen
            frozen.copy_layout_from(sim)
            # The whole mjData, derived quantities included: after mj_step they are those of
            # the step's start, which the energy's snapshot reads; mj_forward on the state
            # alone would give fresher ones and another energy.
            mujoco.mj_copyData(frozen.data, sim.model, sim.data)
            self._job = self._background.submit(self.refine, frozen, q_target.copy(),
                                                action.copy())
            self._job_step = self._step
        latest = self._latest
        if latest is None:
            return None
        offsets = latest.offset[self.searched] / self.radius
        return PSOResult(action=self.actions_for(action, offsets[None])[0],
                         energy=latest.energy, seed_energy=latest.seed_energy,
                         offset=latest.offset, iterations=latest.iterations,
                         evaluations=latest.evaluations)

    def pose_energy(self, offsets: np.ndarray) -> np.ndarray:
        """w_pose·E_pose (P,) of normalised offsets (P, D): distance to the IK targets plus
        distance to the previous step's refinement."""
        cfg = self.config
        energy = cfg.w_pose * np.mean(offsets * offsets, axis=1)
        if self._previous is not None and cfg.w_smooth > 0:
            change = offsets - self._previous
            energy = energy + cfg.w_smooth * np.mean(change * change, axis=1)
        return energy

    def evaluate(self, sim: Simulation, q_target: np.ndarray, action: np.ndarray,
                 offsets: np.ndarray) -> np.ndarray:
        """Energies (P,) of normalised offsets (P, D) of the joint targets `q_target` (nu,),
        whose unrefined action is `action` (nu,)."""
        before = self.energy.snapshot(sim.model, sim.data)
        actions = self.actions_for(action, offsets)
        targets = q_target[self.searched] + offsets * self.radius
        obj = self.energy.anchor(sim.data).copy()
        # The state every particle starts from, taken once: restoring it (mj_setState, all
        # that mj_step depends on) costs a tenth of copying the whole mjData per particle.
        state = np.empty(mujoco.mj_stateSize(sim.model, _STATE))
        mujoco.mj_getState(sim.model, sim.data, state, _STATE)
        n = offsets.shape[0]
        task_energy = np.empty(n)
        chunks = np.array_split(np.arange(n), len(self._workers))

        def run(worker: _Worker, rows: np.ndarray) -> None:
            kin, model, data = worker.kinematics, worker.sim.model, worker.sim.data
            worker.sim.copy_layout_from(sim)
            for row in rows.tolist():
                if self.config.gap_of == "targets":
                    kin.qpos[:] = sim.data.qpos
                    kin.qpos[self._target_qpos] = targets[row]
                    mujoco.mj_kinematics(model, kin)
                    gaps = self.energy.finger_gaps(kin, obj)
                mujoco.mj_setState(model, data, state, _STATE)
                self.control.apply(worker.sim, actions[row])
                if self.config.gap_of != "targets":
                    gaps = self.energy.finger_gaps(data, self.energy.anchor(data))
                task_energy[row] = self.energy.task_energy(model, data, gaps, before)

        # The calling thread simulates the first chunk itself (it would only wait), the
        # pool the others.
        futures = [] if self._pool is None else [
            self._pool.submit(run, w, rows)
            for w, rows in zip(self._workers[1:], chunks[1:], strict=True) if len(rows)]
        try:
            run(self._workers[0], chunks[0])
        finally:
            for future in futures:
                future.result()
        return self.pose_energy(offsets) + self.config.w_task * task_energy

    def actions_for(self, action: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Actions (P, nu) of normalised target offsets (P, D) around `action`."""
        gain = self.control.target_gain()[self.searched] * self.radius
        out = np.repeat(action[None], offsets.shape[0], axis=0)
        out[:, self.searched] += offsets * gain
        return np.clip(out, -1.0, 1.0)

    def refine(self, sim: Simulation, q_target: np.ndarray, action: np.ndarray) -> PSOResult:
        """Refine the joint targets `q_target` (nu,) whose control-mode action is `action`
        (the seed); returns the best particle's action, never worse than the seed."""
        cfg = self.config
        dims = len(self.searched)
        best = {"energy": np.inf, "offset": np.zeros(dims), "evaluations": 0}

        def objective(positions: np.ndarray) -> np.ndarray:
            energies = self.evaluate(sim, q_target, action, positions)
            i = int(np.argmin(energies))
            if energies[i] < best["energy"]:
                best["energy"], best["offset"] = float(energies[i]), positions[i].copy()
            best["evaluations"] += positions.shape[0]
            if "seed" not in best:
                best["seed"] = float(energies[0])
            return energies

        init = self._rng.normal(0.0, cfg.init_spread, (cfg.n_particles, dims))
        init += self._rng.uniform(*cfg.synergy_range, (cfg.n_particles, 1)) * self.synergy
        init[0] = 0.0  # the IK solution itself
        if self._previous is not None:
            init[1] = self._previous  # last step's refinement, carried over
        opt = self._optimizer
        opt.init_pos = np.clip(init, -1.0, 1.0)
        seed = int(self._rng.integers(2**32))
        with _GLOBAL_RNG:
            global_state = np.random.get_state()
            np.random.seed(seed)
            try:
                opt.reset()
                opt.optimize(objective, iters=cfg.iterations, verbose=False)
            finally:
                np.random.set_state(global_state)
        if not self.pipelined:  # pipelined: pipeline_step carries it over when it applies
            self._previous = best["offset"].copy()
        offset = np.zeros(action.shape[0])
        offset[self.searched] = best["offset"] * self.radius
        return PSOResult(action=self.actions_for(action, best["offset"][None])[0],
                         energy=best["energy"], seed_energy=best["seed"], offset=offset,
                         iterations=len(opt.cost_history), evaluations=best["evaluations"])
