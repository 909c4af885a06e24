"""Learning from demonstrations: BC, NPG, DAPG, AIRL (with the thesis's extensions) and GAIL.

Algorithms are functions over a config (`backend.learn.configs`), a task
(`backend.sim.tasks`), demonstrations (`backend.core.trajectory.Trajectory`) and a sampler
(`backend.sim.sampler`); they report through `progress` / `checkpoint` callbacks. Nothing in
this package imports FastAPI or the store: the CLI and the workers adapt.
"""
