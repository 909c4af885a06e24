"""Sampling speed on contact-heavy relocate: our batched sampler vs gymnasium-robotics.

All contenders run the released DAPG relocate policy (2×32 tanh MLP, imported with the
restricted unpickler) with the same number of control steps:
  ours             the faster of ThreadedSampler (`--threads` stepper threads) and ProcessSampler
                   (as many worker processes), both one batched policy call per control step
  gymnasium_loop   AdroitHandRelocate-v1, one env, one process, policy per step
  gymnasium_async  gymnasium.vector.AsyncVectorEnv with 2 worker processes
  ceiling          raw mujoco.mj_step on exactly our run's controls in one thread, × cores
Also reported (not a contender): `parallel_physics`, the same raw stepping in `--cores` threads
at once (each its own MjData, an equal share of the episodes): what the cores deliver together
when nothing but physics runs. On a VM whose cores do not scale linearly it is below `ceiling`,
and `vs_parallel_physics` says how close the sampler gets to it.
Last line JSON: {"ours", "gymnasium_loop", "gymnasium_async", "ceiling", "vs_ceiling",
"vs_loop", "vs_async", ...} in control steps per second.

    python benchmarks/sampler.py [--episodes 64] [--threads 2] [--cores 2] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
import warnings
from pathlib import Path

import mujoco
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
warnings.filterwarnings("ignore")

from backend.commands import positive_int  # noqa: E402
from backend.learn.mjrl_import import import_mjrl_policy  # noqa: E402
from backend.sim.sampler import ProcessSampler, ThreadedSampler, batch_envs  # noqa: E402
from backend.sim.tasks import load  # noqa: E402

POLICY = REPO.parent / "shared" / "data" / "dapg" / "policies" / "relocate-v0.pickle"


def bench_ours(task, policy, episodes, threads, envs, seed, kind="threaded"):
    if kind == "process":
        sampler = ProcessSampler(task, n_procs=threads, envs_per_proc=envs // threads)
    else:
        sampler = ThreadedSampler(task, n_envs=envs, n_threads=threads)
    with sampler:
        sampler.sample(policy, min(envs, 4), seed=seed + 1)  # warm-up (thread start, caches)
        start = time.perf_counter()
        trajs = sampler.sample(policy, episodes, seed=seed)
        elapsed = time.perf_counter() - start
    steps = sum(t.length for t in trajs)
    return steps / elapsed, trajs


def raw_physics(task, trajs, sensors=None, ready=None):
    """Raw physics on the same controls, one thread (no observation, reward or policy):
    (control steps, seconds). `sensors=None` is the model our sampler steps (MuJoCo's sensor
    stage off for tasks that do not observe sensors); `sensors=True` is the model as gymnasium
    steps it. `ready`, a barrier, is waited on after the set-up and before the clock starts."""
    model = task.new_model(sensors=sensors)
    data = mujoco.MjData(model)
    controls = [task.act_mean + np.clip(t.actions, -1, 1) * task.act_rng for t in trajs]
    if ready is not None:
        ready.wait()
    start = time.perf_counter()
    steps = 0
    for traj, ctrl in zip(trajs, controls, strict=True):
        task.set_state(model, data, traj.init_state)
        for row in ctrl:
            data.ctrl[:] = row
            mujoco.mj_step(model, data, nstep=task.config.frame_skip)
        steps += len(ctrl)
    return steps, time.perf_counter() - start


def bench_ceiling(task, trajs, sensors=None):
    """Raw physics in one thread, control steps per second."""
    steps, seconds = raw_physics(task, trajs, sensors)
    return steps / seconds


def bench_parallel_physics(task, trajs, n_threads):
    """Raw physics in `n_threads` threads at once (mj_step releases the GIL), each on its own
    MjData and an equal share of the episodes: total control steps per second from the common
    start (after every thread's set-up) to the last finish."""
    seconds = [0.0] * n_threads
    ready = threading.Barrier(n_threads)

    def run(k):
        _, seconds[k] = raw_physics(task, trajs[k::n_threads], ready=ready)

    threads = [threading.Thread(target=run, args=(k,)) for k in range(n_threads)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return sum(t.length for t in trajs) / max(seconds)


def make_gym_env():
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make("AdroitHandRelocate-v1", max_episode_steps=200)


def bench_gym_loop(policy, trajs):
    env = make_gym_env()
    steps = 0
    start = time.perf_counter()
    for traj in trajs:
        obs, _ = env.reset(options={"initial_state_dict": traj.init_state})
        for _ in range(traj.length):
            action = policy.mean(obs[None])[0]
            obs, _, _, _, _ = env.step(action)
            steps += 1
    return steps / (time.perf_counter() - start)


def bench_gym_async(policy, total_steps, workers=2):
    import gymnasium as gym

    envs = gym.vector.AsyncVectorEnv([make_gym_env] * workers)
    obs, _ = envs.reset(seed=0)
    envs.step(policy.mean(obs))  # warm-up: worker start-up is not counted
    steps = 0
    start = time.perf_counter()
    while steps < total_steps:
        obs, _, _, _, _ = envs.step(policy.mean(obs))
        steps += workers
    elapsed = time.perf_counter() - start
    envs.close()
    return steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--envs", type=positive_int, default=None,
                        help="simulations stepped together, split over --threads (default: "
                             "the samplers' own, ENVS_PER_THREAD per thread)")
    parser.add_argument("--cores", type=int, default=os.cpu_count() or 2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    args.envs = batch_envs(args.threads, args.envs)
    if args.envs < args.threads:
        parser.error(f"--envs {args.envs} is fewer than --threads {args.threads}")

    task = load("relocate")
    policy = import_mjrl_policy(POLICY, obs_dim=task.obs_dim, act_dim=task.act_dim).snapshot()
    # The VM's speed drifts by tens of percent between minutes, so the contenders run in
    # interleaved rounds and every ratio is taken within a round (median over rounds).
    rounds = []
    for r in range(args.rounds):
        threaded, trajs = bench_ours(task, policy, args.episodes, args.threads, args.envs, args.seed)
        process, trajs_p = bench_ours(task, policy, args.episodes, args.threads, args.envs,
                                      args.seed, kind="process")
        same = all(np.array_equal(a.observations, b.observations)
                   for a, b in zip(trajs, trajs_p, strict=True))
        single = bench_ceiling(task, trajs)
        single_sensors = bench_ceiling(task, trajs, sensors=True)
        parallel = bench_parallel_physics(task, trajs, args.cores)
        loop = bench_gym_loop(policy, trajs)
        vec = bench_gym_async(policy, sum(t.length for t in trajs))
        row = {"threaded": threaded, "process": process, "single": single,
               "single_sensors": single_sensors, "loop": loop, "async": vec,
               "ceiling": single * args.cores, "parallel": parallel,
               "ours": max(threaded, process)}
        rounds.append(row)
        print(f"round {r + 1}: threaded {threaded:.0f}, process {process:.0f} (identical "
              f"trajectories: {same}), physics {single:.0f}/thread (sensors on {single_sensors:.0f}) "
              f"× {args.cores} = {row['ceiling']:.0f} ({args.cores} threads at once {parallel:.0f}), "
              f"gymnasium loop {loop:.0f}, "
              f"AsyncVectorEnv(2) {vec:.0f} steps/s", flush=True)
    total = sum(t.length for t in trajs)
    lifted = float(np.mean([np.mean(t.qpos[:, 32] > 0.005) for t in trajs]))  # OBJTz > 5 mm
    success = float(np.mean([task.episode_success(t.goal_achieved) for t in trajs]))
    print(f"{total} steps per contender per round; object lifted on {lifted:.0%} of steps, "
          f"{success:.0%} of episodes succeed (contact-heavy)", flush=True)
    med = lambda key: float(np.median([row[key] for row in rounds]))  # noqa: E731
    ratio = lambda a, b: float(np.median([row[a] / row[b] for row in rounds]))  # noqa: E731
    print(json.dumps({
        "ours": round(med("ours"), 1), "gymnasium_loop": round(med("loop"), 1),
        "gymnasium_async": round(med("async"), 1), "ceiling": round(med("ceiling"), 1),
        "vs_ceiling": round(ratio("ours", "ceiling"), 3), "vs_loop": round(ratio("ours", "loop"), 3),
        "vs_async": round(ratio("ours", "async"), 3),
        "ours_threaded": round(med("threaded"), 1), "ours_process": round(med("process"), 1),
        "threaded_vs_ceiling": round(ratio("threaded", "ceiling"), 3),
        "process_vs_ceiling": round(ratio("process", "ceiling"), 3),
        "rounds": args.rounds, "steps": total, "threads": args.threads, "cores": args.cores,
        "single_thread_physics": round(med("single"), 1),
        "single_thread_physics_with_sensors": round(med("single_sensors"), 1),
        "parallel_physics": round(med("parallel"), 1),
        "vs_parallel_physics": round(ratio("ours", "parallel"), 3),
        "physics_scaling": round(ratio("parallel", "single"), 3),
        "lifted_fraction": round(lifted, 3), "episode_success": round(success, 3)}))


if __name__ == "__main__":
    main()
