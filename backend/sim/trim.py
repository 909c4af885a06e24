"""Cutting a recorded demo's head or tail into a new trajectory that replays as recorded.

A cut tail keeps the demo's initial state. A cut head needs the simulator's state at the new
first step: it is rebuilt from the demo's recorded joint positions and velocities at that
step (the full MuJoCo qpos/qvel, which the studio and the synthetic demonstrator record) and
the task's other state (the target) from the initial state. Demos without qpos/qvel (DAPG
pickles) can have their tail cut only. Must not import the store or FastAPI.
"""

from __future__ import annotations

import mujoco
import numpy as np

from backend.core.trajectory import Trajectory
from backend.sim.env import Simulation
from backend.sim.tasks import load


class TrimError(ValueError):
    """A cut that is outside the episode or that this demo cannot take."""


def trim_trajectory(traj: Trajectory, start: int, stop: int, *, control: str = "position"
                    ) -> Trajectory:
    """Steps [start, stop) of `traj` as a demo of its own (init_state at step `start`)."""
    if not (isinstance(start, int) and isinstance(stop, int)) or not 0 <= start < stop <= traj.length:
        raise TrimError(f"keep steps [start, stop) with 0 <= start < stop <= {traj.length} "
                        f"(the demo's length), got [{start}, {stop})")
    if (start, stop) == (0, traj.length):
        raise TrimError(f"[0, {traj.length}) keeps the whole demo: nothing to cut")
    piece = traj.slice(start, stop)
    if start == 0:
        return piece
    if traj.qpos is None or traj.qvel is None or not traj.init_state:
        raise TrimError("this demo has no recorded joint positions/velocities (or no initial "
                        "state), so its head cannot be cut: only its tail (start 0)")
    sim = Simulation(load(traj.task, control=control))
    sim.reset(traj.init_state)
    sim.data.qpos[:] = traj.qpos[start]
    sim.data.qvel[:] = traj.qvel[start]
    mujoco.mj_forward(sim.model, sim.data)
    state = {k: np.asarray(v).copy() for k, v in sim.get_state().items()}
    return Trajectory(**{**{name: getattr(piece, name) for name in piece.__dataclass_fields__},
                         "init_state": state})
