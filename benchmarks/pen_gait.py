"""Measure the pen demonstrator's gait table from the released DAPG pen policy.

The synthetic pen demonstrator (backend.retarget.synthetic_pen) moves its wrist and fingers
along the joint trajectory the released DAPG pen policy (trained on the human pen demos)
follows for a goal orientation: the policy's mean actions are rolled out from the task's
initial states, the hand's 24 joints (WRJ1…THJ0) are read at the time knots `KNOTS` (control
steps), and a least-squares fit linear in the goal's Euler angles (x, y; the task samples
both in [−1, 1] rad) gives, per knot and joint, q = c0 + cx·ex + cy·ey. Episodes the policy
fails are left out of the fit.

    python benchmarks/pen_gait.py [--episodes 300] [--seed 3] \
        [--policy ../shared/data/dapg/policies/pen-v0.pickle]

Prints the table as Python (paste it into backend/retarget/pen_gait.py), then one JSON line:
{"episodes", "policy_successes", "fit_rms_rad", "open_loop_successes", "open_loop_episodes"}
— the last two replay the fitted table (no tracker, no noise) as joint targets through
position control on fresh initial states.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DEXSTUDIO_SHARED", REPO.parent / "shared"))
sys.path.insert(0, str(REPO))

from backend.learn.mjrl_import import import_mjrl_policy  # noqa: E402
from backend.retarget.control import PositionControl  # noqa: E402
from backend.retarget.pen_gait import KNOTS, goal_euler, joints_at  # noqa: E402
from backend.sim.env import Simulation  # noqa: E402
from backend.sim.rollout import Rollout, initial_state  # noqa: E402
from backend.sim.tasks import load  # noqa: E402


def features(euler: np.ndarray) -> np.ndarray:
    return np.array([1.0, euler[0], euler[1]])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--policy", default=str(SHARED / "data" / "dapg" / "policies" / "pen-v0.pickle"),
                        help="the released DAPG pen policy (default: $DEXSTUDIO_SHARED or ../shared beside the checkout)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    task = load("pen")
    policy = import_mjrl_policy(args.policy, obs_dim=task.obs_dim, act_dim=task.act_dim)
    sim = Simulation(task)
    rows, targets = [], []
    for episode in range(args.episodes):
        state = initial_state(task, args.seed, episode)
        rollout = Rollout(sim, state)
        joints = []
        for _ in range(task.config.horizon):
            rollout.step(policy.mean_action(sim.observe()[None])[0])
            joints.append(sim.data.qpos[:24].copy())
        if rollout.success:
            rows.append(features(goal_euler(state["desired_orien"])))
            targets.append(np.array(joints)[list(KNOTS)].reshape(-1))
    rows, targets = np.array(rows), np.array(targets)
    coef, *_ = np.linalg.lstsq(rows, targets, rcond=None)
    rms = float(np.sqrt(np.mean((targets - rows @ coef) ** 2)))
    table = coef.reshape(3, len(KNOTS), 24).transpose(1, 2, 0)  # (knot, joint, c0/cx/cy)
    print("GAIT = np.array([")
    for knot in table:
        print("    [" + ", ".join("(" + ", ".join(f"{v:.3f}" for v in c) + ")" for c in knot)
              + "],")
    print("])")
    # Replay the fitted table open loop (the same function the demonstrator uses).
    control = PositionControl()
    control.configure(sim)
    replays = 40
    ok = 0
    for episode in range(replays):
        state = initial_state(task, args.seed + 1, episode)
        rollout = Rollout(sim, state, apply=control.apply)
        control.reset()
        euler = goal_euler(state["desired_orien"])
        previous = None
        for k in range(task.config.horizon):
            q = joints_at(table, euler, k * sim.model.opt.timestep * sim.frame_skip)
            rate = np.zeros(24) if previous is None else (q - previous) / 0.01
            previous = q
            rollout.step(control.command(sim, q, rate))
        ok += rollout.success
    print(json.dumps({"episodes": args.episodes, "policy_successes": len(rows),
                      "fit_rms_rad": round(rms, 3), "open_loop_successes": ok,
                      "open_loop_episodes": replays}))


if __name__ == "__main__":
    main()
