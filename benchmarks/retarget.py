"""Retargeting speed and the success uplift PSO gives the synthetic demonstrator (relocate,
door, hammer).

Every episode is one demonstration of the synthetic demonstrator (backend.retarget.synthetic)
with its default imperfections (tracking noise, slowly varying finger errors under
self-occlusion, latency, misjudged positions, closure timing and force without haptic
feedback), retargeted online through the full path into the simulation. The same
demonstrators, scenes and keypoint streams are replayed in three modes:

  no_pso     position control, PSO off
  pso        position control, PSO on (16 particles × 5 iterations, thesis settings)
  velocity   velocity control, PSO off (thesis 5.1)

Rates are control steps per second including the simulation step: `hz_no_pso` over every
step of the no-PSO runs, `hz_pso` over the PSO runs' steps where PSO was active and the hand
touched the object. Both are wall-clock; `hz_no_pso_cpu` is the no-PSO rate from the control
thread's CPU time, which other processes on a shared machine do not inflate (caches and clock
speed still do). `uplift` = successes_pso / successes_no_pso (null when no-PSO had none).

    python benchmarks/retarget.py [--task relocate|door|hammer|pen] [--episodes 50]
                                  [--noise-mm 6] [--seed 0] [--demonstrators 10]
                                  [--pso-set KEY=VALUE ...] [--skip-velocity]

`--pso-set` changes a swarm setting (a PSOConfig field, e.g. `radius_base_m=0.01`; checked
against its range before anything runs) for the PSO mode; `pso_config` in the JSON line is
the one used.

The task's synthetic demonstrator and PSO energy come from backend.retarget.task_registry;
"touched the object" is the ball for relocate, the latch and handle for door, the hammer for
hammer, the pen for pen.

Last line JSON: {"task", "hz_no_pso", "hz_pso", "episodes", "successes_no_pso",
"successes_pso", "uplift", "successes_velocity", ...}.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from backend.retarget.calibration import calibrate  # noqa: E402
from backend.retarget.ik import HandKinematics  # noqa: E402
from backend.retarget.pso import PSOConfig  # noqa: E402
from backend.retarget.retargeter import (  # noqa: E402
    OnlineRetargeter,
    RetargetConfig,
    run_episode,
)
from backend.retarget.task_registry import RETARGET_TASKS, retarget_task  # noqa: E402
from backend.sim.env import Simulation  # noqa: E402
from backend.sim.rollout import initial_state  # noqa: E402
from backend.sim.tasks import load  # noqa: E402


def touching(model: mujoco.MjModel, data: mujoco.MjData, obj_body: int) -> bool:
    """Whether a hand geom touches the object."""
    if not data.ncon:
        return False
    bodies = model.geom_bodyid[data.contact.geom[:data.ncon]]
    with_obj = (bodies == obj_body).any(axis=1)
    other = np.where(bodies[:, 0] == obj_body, bodies[:, 1], bodies[:, 0])
    # The arm and hand: the forearm's subtree (door's latch also touches the door itself).
    forearm = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "forearm")
    return bool(np.any(with_obj & (model.body_rootid[other] == forearm)))


def run_mode(task, episodes, demonstrators, synthetic, seed, *, control, pso_enabled,
             pso_overrides=None):
    """Success flags and timing of one mode over all episodes (`pso_overrides`: PSOConfig
    fields set for the swarm)."""
    if task.config.control != control:  # velocity control runs in the velocity-control MDP
        task = load(task.name, control=control)
    entry = retarget_task(task.name)
    obj_body = mujoco.mj_name2id(task.model, mujoco.mjtObj.mjOBJ_BODY, entry.grasped_body)
    make_demonstrator = entry.demonstrator
    hand_rest = HandKinematics(task).rest
    successes, step_ms, pso_ms, pso_iterations, cpu_ms = [], [], [], [], []
    clock = {"cpu": None}
    sim = Simulation(task)
    for d in range(demonstrators):
        demo = make_demonstrator(task, config=synthetic, seed=seed * 1000 + d)
        calibration = calibrate(demo.neutral_capture(seed=d), hand_rest)
        config = RetargetConfig(control=control, pso_enabled=pso_enabled,
                                pso=PSOConfig(**{**(pso_overrides or {}),
                                                 "seed": seed * 1000 + d}))
        rt = OnlineRetargeter(task, sim, config=config, calibration=calibration,
                              workspace=demo.workspace)

        def on_step(timings, ms, rt=rt):
            step_ms.append(ms)
            # This thread's CPU time from one step's end to the next: the retargeting and the
            # physics (the frames are generated before the episode), not what other
            # processes take from the cores; with PSO the swarm's threads are not counted.
            now = time.thread_time()
            if clock["cpu"] is not None:
                cpu_ms.append((now - clock["cpu"]) * 1e3)
            clock["cpu"] = now
            if timings.pso_active and touching(rt.sim.model, rt.sim.data, obj_body):
                pso_ms.append(ms)

        if rt.pso is not None:
            refine = rt.pso.refine

            def counted(*a, refine=refine):
                result = refine(*a)
                pso_iterations.append(result.iterations)
                return result

            rt.pso.refine = counted
        try:
            for episode in range(d, episodes, demonstrators):
                state = initial_state(task, seed, episode)
                frames = demo.episode(state, steps=task.config.horizon,
                                      seed=seed * 100_003 + episode)
                clock["cpu"] = None  # the reset between episodes is not a step
                _, stats = run_episode(rt, frames, state, on_step=on_step)
                successes.append((episode, stats.success))
        finally:
            rt.close()
    flags = [ok for _, ok in sorted(successes)]
    result = {"successes": int(sum(flags)), "per_episode": [int(f) for f in flags],
              "hz": 1e3 / float(np.mean(step_ms)),
              "hz_cpu": 1e3 / float(np.mean(cpu_ms)),
              "step_ms_p50": float(np.percentile(step_ms, 50)),
              "step_ms_p95": float(np.percentile(step_ms, 95))}
    if pso_ms:
        result.update({"hz_pso_contact": 1e3 / float(np.mean(pso_ms)),
                       "pso_step_ms_p50": float(np.percentile(pso_ms, 50)),
                       "pso_step_ms_p95": float(np.percentile(pso_ms, 95)),
                       "pso_steps_under_contact": len(pso_ms),
                       "pso_mean_iterations": float(np.mean(pso_iterations))})
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="relocate", choices=sorted(RETARGET_TASKS))
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--demonstrators", type=int, default=10,
                        help="distinct synthetic demonstrators (hand sizes) the episodes cycle")
    parser.add_argument("--noise-mm", type=float, default=None,
                        help="tracking noise (default: SyntheticConfig's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-velocity", action="store_true")
    parser.add_argument("--pso-set", action="append", default=[], metavar="KEY=VALUE",
                        help="swarm setting for the PSO mode (repeatable), a PSOConfig field, "
                             "e.g. --pso-set radius_base_m=0.01")
    args = parser.parse_args()
    try:
        pso_overrides = PSOConfig.parse_overrides(args.pso_set)
        pso_config = PSOConfig(**pso_overrides)
    except ValueError as exc:  # ConfigError names the setting and the bad value
        parser.error(f"--pso-set: {exc}")
    logging.basicConfig(level=logging.ERROR)
    task = load(args.task)
    config_class = retarget_task(task.name).synthetic_config
    synthetic = (config_class() if args.noise_mm is None
                 else config_class(noise_mm=args.noise_mm))
    demonstrators = max(1, min(args.demonstrators, args.episodes))
    started = time.perf_counter()
    modes = {"no_pso": ("position", False), "pso": ("position", True)}
    if not args.skip_velocity:
        modes["velocity"] = ("velocity", False)
    results = {}
    for name, (control, pso) in modes.items():
        t0 = time.perf_counter()
        results[name] = run_mode(task, args.episodes, demonstrators, synthetic, args.seed,
                                 control=control, pso_enabled=pso, pso_overrides=pso_overrides)
        results[name]["wall_s"] = round(time.perf_counter() - t0, 1)
        r = results[name]
        print(f"{name:9s} successes {r['successes']:3d}/{args.episodes}  {r['hz']:7.0f} Hz "
              + ("" if pso else f"(CPU {r['hz_cpu']:.0f} Hz) ")
              + f"(p50 {r['step_ms_p50']:.2f} ms, p95 {r['step_ms_p95']:.2f} ms)"
              + (f"  PSO under contact {r['hz_pso_contact']:.1f} Hz "
                 f"(p50 {r['pso_step_ms_p50']:.1f} ms, {r['pso_mean_iterations']:.1f} it)"
                 if "hz_pso_contact" in r else "") + f"  [{r['wall_s']} s]", flush=True)
    no_pso, pso = results["no_pso"]["successes"], results["pso"]["successes"]
    out = {
        "task": task.name,
        "hz_no_pso": round(results["no_pso"]["hz"], 1),
        "hz_pso": round(results["pso"].get("hz_pso_contact", float("nan")), 1),
        "episodes": args.episodes,
        "successes_no_pso": no_pso,
        "successes_pso": pso,
        "uplift": round(pso / no_pso, 2) if no_pso else None,
        "successes_velocity": results.get("velocity", {}).get("successes"),
        "velocity_uplift": (round(results["velocity"]["successes"] / no_pso, 2)
                            if "velocity" in results and no_pso else None),
        "hz_pso_all_steps": round(results["pso"]["hz"], 1),
        "pso_step_ms_p50": round(results["pso"].get("pso_step_ms_p50", float("nan")), 2),
        "pso_step_ms_p95": round(results["pso"].get("pso_step_ms_p95", float("nan")), 2),
        "pso_mean_iterations": round(results["pso"].get("pso_mean_iterations", 0.0), 2),
        "no_pso_step_ms_p95": round(results["no_pso"]["step_ms_p95"], 3),
        "hz_no_pso_cpu": round(results["no_pso"]["hz_cpu"], 1),
        "per_episode": {k: v["per_episode"] for k, v in results.items()},
        "synthetic": synthetic.to_dict(), "pso_config": pso_config.to_dict(),
        "demonstrators": demonstrators, "seed": args.seed, "cores": os.cpu_count(),
        "wall_s": round(time.perf_counter() - started, 1),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
