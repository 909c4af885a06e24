"""Which OpenGL back-end MuJoCo renders offscreen with, chosen before MuJoCo is imported.

MuJoCo reads `MUJOCO_GL` once, when `import mujoco` runs (`mujoco/rendering/classic/
gl_context.py`), and binds `mujoco.Renderer` to that back-end for the life of the process.
Unset, Linux gets GLFW, which needs a display: every headless server, worker and CI machine
would fail to render. So `backend/__init__.py` calls `choose_gl_backend()` before any of our
modules imports MuJoCo:

- a `MUJOCO_GL` already set by the user wins (e.g. `glfw` on a desktop);
- otherwise EGL if its libraries load (Mesa's software driver or a GPU: no display needed),
  else OSMesa if libOSMesa loads, else nothing is set (MuJoCo's default).

Only a back-end whose library loads is chosen, because `MUJOCO_GL=osmesa` without libOSMesa
makes `import mujoco` itself raise (AttributeError in PyOpenGL), not only rendering. A
process that imported MuJoCo before DexStudio keeps MuJoCo's choice: setting the variable
then changes nothing, and `backend.sim.render` says how to fix a failing render.

Rendering in a subprocess was the alternative; it would cost a second interpreter (~1 s of
imports) per video and a copy of the state, for no gain once the variable is set this early.
Standard library only: this runs on every `import backend`.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from collections.abc import MutableMapping

#: Back-end → shared libraries it needs (PyOpenGL loads libOpenGL or libGL for the GL calls).
_LIBRARIES: dict[str, tuple[tuple[str, ...], ...]] = {
    "egl": (("libEGL.so.1",), ("libOpenGL.so.0", "libGL.so.1")),
    "osmesa": (("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so"),),
}


def _loads(names: tuple[str, ...]) -> bool:
    for name in names:
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


def available_backends() -> list[str]:
    """The headless back-ends whose libraries load here, preferred first (egl, osmesa)."""
    if not sys.platform.startswith("linux"):
        return []  # macOS and Windows render through their native GL without a display
    return [backend for backend, needs in _LIBRARIES.items()
            if all(_loads(alternatives) for alternatives in needs)]


def choose_gl_backend(environ: MutableMapping[str, str] | None = None) -> str | None:
    """Set `MUJOCO_GL` to a headless back-end unless it is set or MuJoCo is already imported;
    returns the back-end in effect (None: MuJoCo's own default)."""
    environ = os.environ if environ is None else environ
    if environ.get("MUJOCO_GL"):
        return environ["MUJOCO_GL"]
    if "mujoco" in sys.modules:
        return None  # too late to matter; see the module docstring
    for backend in available_backends():
        environ["MUJOCO_GL"] = backend
        return backend
    return None


def missing_packages_hint() -> str:
    """What to install on Debian/Ubuntu for headless rendering (what `make install` does)."""
    return ("install Mesa's EGL and software driver (Debian: apt-get install libegl1 "
            "libegl-mesa0 libgl1-mesa-dri libopengl0; `make install` does this) and run with "
            "MUJOCO_GL=egl, or libosmesa6 with MUJOCO_GL=osmesa")
