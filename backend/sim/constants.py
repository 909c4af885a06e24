"""Names and numbers of the Adroit model in one place: asset location, actuator, site, body names.

Everything here is read from (or must agree with) the MJCF that ships inside the
`gymnasium-robotics` wheel. This module imports nothing heavier than the standard library.
"""

from __future__ import annotations

import importlib.util
from functools import cache
from pathlib import Path

TASK_NAMES = ("relocate", "door", "hammer", "pen")
# Default episode lengths in control steps (gymnasium-robotics' max_episode_steps; DAPG's).
HORIZONS = {"relocate": 200, "door": 200, "hammer": 200, "pen": 100}

# The two MDPs of each task (backend.sim.tasks.TaskConfig.control): the Adroit position
# servos, or velocity servos with the hand's joint velocities observed (thesis 5.1).
CONTROL_MODES = ("position", "velocity")

# Physics: the MDP of mj_envs / gymnasium-robotics v1 (solver settings live in the MJCF).
TIMESTEP = 0.002
FRAME_SKIP = 5

# Simulations a sampler thread steps in lockstep by default (why 8: backend/sim/sampler.py).
ENVS_PER_THREAD = 8

# Finger actuators (24) in model order; the base/arm actuators precede them and differ per task.
FINGER_ACTUATORS = (
    "A_WRJ1", "A_WRJ0",
    "A_FFJ3", "A_FFJ2", "A_FFJ1", "A_FFJ0",
    "A_MFJ3", "A_MFJ2", "A_MFJ1", "A_MFJ0",
    "A_RFJ3", "A_RFJ2", "A_RFJ1", "A_RFJ0",
    "A_LFJ4", "A_LFJ3", "A_LFJ2", "A_LFJ1", "A_LFJ0",
    "A_THJ4", "A_THJ3", "A_THJ2", "A_THJ1", "A_THJ0",
)
BASE_JOINTS = ("ARTx", "ARTy", "ARTz", "ARRx", "ARRy", "ARRz")

# Sites and bodies used by observations and rewards.
GRASP_SITE = "S_grasp"  # point below the middle of the palm (p_H in the thesis)
FINGERTIP_SITES = ("S_fftip", "S_mftip", "S_rftip", "S_lftip", "S_thtip")

# Geom groups: 0-2 visual, 3 markers, 4 collision meshes (hidden in the studio).
COLLISION_GEOM_GROUP = 4

# The studio's default view of the table from the demonstrator's side (viser's initial camera,
# world frame, metres) and viser's vertical field of view (three.js' default). Videos rendered
# from the "studio" camera use the same view, so they look like the studio.
STUDIO_CAMERA_POSITION = (0.3, -1.05, 0.8)
STUDIO_CAMERA_LOOK_AT = (0.0, -0.05, 0.12)
STUDIO_CAMERA_FOVY_DEG = 75.0


@cache
def assets_dir() -> Path:
    """Folder of the Adroit MJCF files inside the installed gymnasium-robotics package.

    Located with `find_spec` so that gymnasium_robotics' `__init__` (env registration and its
    reward-version warning) is not executed just to find a file.
    """
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError(
            "gymnasium-robotics is not installed; it provides the Adroit hand model "
            "(pip install gymnasium-robotics==1.4.2)")
    path = Path(next(iter(spec.submodule_search_locations))) / "envs" / "assets" / "adroit_hand"
    if not path.is_dir():
        raise RuntimeError(f"Adroit assets not found at {path}")
    return path


def task_xml(task: str) -> Path:
    """Path of a task's MJCF file."""
    if task not in TASK_NAMES:
        raise KeyError(f"unknown task {task!r}; expected one of {', '.join(TASK_NAMES)}")
    return assets_dir() / f"adroit_{task}.xml"
