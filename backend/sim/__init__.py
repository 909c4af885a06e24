"""Tasks, simulation, samplers and rendering; importing the package registers the tasks with
Gymnasium (`DexStudio/Relocate-v1`, …; backend/sim/registration.py)."""

from backend.sim.registration import register_envs

register_envs()
