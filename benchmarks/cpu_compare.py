"""CPU cost of the same work in two checkouts: did a change make sampling or retargeting dearer?

Wall-clock rates on a shared machine swing with whatever else runs; the CPU time a process
spends on a fixed piece of work hardly does. For each checkout, alternating `--rounds` times:

  sampler   `ThreadedSampler` with one stepper thread, `--episodes` relocate episodes of the
            released DAPG policy: control steps per CPU second of the process
  retarget  `benchmarks/retarget.py` of that checkout, relocate, `--retarget-episodes`
            episodes without and with PSO: CPU seconds of the whole script (the same work in
            both, which its successes confirm)

    python benchmarks/cpu_compare.py --before ../old-checkout --after . [--rounds 3]

Each checkout runs with its own code (PYTHONPATH) and this interpreter's packages. The released
policy is read from `$DEXSTUDIO_SHARED/data/dapg/policies` (default: `shared/` beside the
`--after` checkout). Last line JSON: {"before", "after", "rounds", "sampler_steps_per_cpu_s":
{"before": [...], "after": [...], "ratio"}, "retarget_cpu_s": {...}, "retarget_successes":
{"before": [...], "after": [...]}}; a ratio is after / before of the medians (sampler: above 1
is faster; retarget: below 1 is cheaper).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
from pathlib import Path

SAMPLER = r'''
import json, sys, time, warnings
warnings.filterwarnings("ignore")
from pathlib import Path
from backend.learn.mjrl_import import import_mjrl_policy
from backend.sim.sampler import ThreadedSampler
from backend.sim.tasks import load
task = load("relocate")
policy = import_mjrl_policy(Path(sys.argv[1]), obs_dim=task.obs_dim,
                            act_dim=task.act_dim).snapshot()
with ThreadedSampler(task, n_envs=8, n_threads=1) as sampler:
    sampler.sample(policy, 4, seed=1)  # warm-up
    start = time.process_time()
    trajs = sampler.sample(policy, int(sys.argv[2]), seed=0)
    cpu = time.process_time() - start
print(json.dumps({"steps_per_cpu_s": sum(t.length for t in trajs) / cpu}))
'''


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _last_json(stdout: str, what: str) -> dict:
    lines = stdout.strip().splitlines()
    if not lines:
        raise SystemExit(f"{what} printed nothing")
    return json.loads(lines[-1])


def measure(checkout: Path, policy: Path, episodes: int, retarget_episodes: int) -> dict:
    """One round's figures for one checkout."""
    env = {**os.environ, "PYTHONPATH": str(checkout), "OMP_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, "-c", SAMPLER, str(policy), str(episodes)],
                         cwd=checkout, env=env, capture_output=True, text=True, check=True)
    sampler = _last_json(run.stdout, f"{checkout}: sampler")["steps_per_cpu_s"]
    script = checkout / "benchmarks" / "retarget.py"
    argv = [sys.executable, str(script), "--episodes", str(retarget_episodes),
            "--demonstrators", "2", "--skip-velocity"]
    # Older checkouts' retarget benchmark knew relocate only and had no --task.
    if "--task" in script.read_text():
        argv += ["--task", "relocate"]
    before = _children_cpu()
    run = subprocess.run(argv, cwd=checkout, env=env, capture_output=True, text=True, check=True)
    cpu = _children_cpu() - before
    result = _last_json(run.stdout, f"{checkout}: retarget")
    return {"sampler": sampler, "retarget_cpu_s": cpu,
            "successes": [result["successes_no_pso"], result["successes_pso"]]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--before", type=Path, required=True, help="checkout before the change")
    p.add_argument("--after", type=Path, required=True, help="checkout after the change")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--episodes", type=int, default=32, help="sampled episodes per round")
    p.add_argument("--retarget-episodes", type=int, default=4)
    args = p.parse_args(argv)
    for name in ("before", "after"):
        if not (getattr(args, name) / "backend").is_dir():
            p.error(f"--{name} {getattr(args, name)} is not a DexStudio checkout")
    if args.rounds < 1:
        p.error(f"--rounds must be at least 1, got {args.rounds}")
    shared = Path(os.environ.get("DEXSTUDIO_SHARED", args.after.resolve().parent / "shared"))
    policy = shared / "data" / "dapg" / "policies" / "relocate-v0.pickle"
    if not policy.is_file():
        p.error(f"the released relocate policy is not at {policy} (set DEXSTUDIO_SHARED)")

    rows: dict[str, list[dict]] = {"before": [], "after": []}
    for round_ in range(1, args.rounds + 1):
        for name in ("before", "after"):
            row = measure(getattr(args, name).resolve(), policy, args.episodes,
                          args.retarget_episodes)
            rows[name].append(row)
            print(json.dumps({"round": round_, "checkout": name, **row}), flush=True)

    def series(key: str, digits: int) -> dict:
        out = {name: [round(r[key], digits) for r in rows[name]] for name in rows}
        out["ratio"] = round(statistics.median(out["after"]) / statistics.median(out["before"]), 3)
        return out

    print(json.dumps({
        "before": str(args.before), "after": str(args.after), "rounds": args.rounds,
        "sampler_steps_per_cpu_s": series("sampler", 1),
        "retarget_cpu_s": series("retarget_cpu_s", 1),
        "retarget_successes": {name: [r["successes"] for r in rows[name]] for name in rows},
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
