"""DexStudio's backend package.

Importing it picks MuJoCo's offscreen OpenGL back-end (`MUJOCO_GL`) before any DexStudio
module imports MuJoCo, which reads the variable only at its own import (backend/core/gl.py).
"""

from backend.core.gl import choose_gl_backend

choose_gl_backend()
