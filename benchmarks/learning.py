"""Learning-quality benchmark: success-rate curve of one algorithm on one task.

Examples (issue 3, each prints per-iteration lines, then one JSON line last):

    # DAPG on the 25 real human door demos (target: ≥ 90% within 42 iterations, ≤ 20 min)
    python benchmarks/learning.py --algo dapg --task door
    # ... on the same demos replayed open-loop in this simulator (they then start from rest)
    python benchmarks/learning.py --algo dapg --task door --replayed
    # BC alone on the same demos; NPG from scratch for a few iterations
    python benchmarks/learning.py --algo bc --task door
    python benchmarks/learning.py --algo npg --task door --iterations 5
    # AIRL vanilla vs AIRL + masking on relocate, 25 expert demos from the released policy
    python benchmarks/learning.py --preset "AIRL vanilla" --task relocate --iterations 100
    python benchmarks/learning.py --preset "AIRL + masking" --task relocate --iterations 100
    # transfer (thesis 5.6): hammer and pen, 50 expert demos, AIRL + masking vs DAPG
    python benchmarks/learning.py --preset "AIRL + masking" --task hammer
    python benchmarks/learning.py --algo dapg --task pen

Demonstrations: door defaults to the DAPG human demos; the other tasks to `--n-demos` expert
episodes (25, or 50 for hammer and pen) rolled out with the mean action of the released DAPG
policy, or with actions sampled from its Gaussian (`--expert-actions sampled`: demos with the
spread of a stochastic expert, which narrows the log π gap between the demos and the
BC-initialised generator's own samples from +25 vs +11 to +5.5 vs −0.5 nats on relocate; on
its own it did not stop AIRL's early collapse, the discriminator warm-up of AIRLConfig did).

Last line: {"algo", "task", "preset", "iterations_to_90", "minutes_to_90", "final_success",
"curve", "iterations_to_90_sampled", "minutes_to_90_sampled", "sampled_curve"}: `curve` and
`iterations_to_90` are the deterministic (mean-action) evaluation on fixed initial states after
each iteration, the `sampled` keys the success of that iteration's training batch (the
stochastic policy: what mjrl's DAPG logs as `success_rate`); the full history goes to `--out`
(default benchmarks/results/learning-<algo>-<task>-seed<S>.json).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DAPG_DATA = SHARED / "data" / "dapg"
sys.path.insert(0, str(REPO))

from backend.commands import ENVS_HELP, positive_int  # noqa: E402
from backend.learn.configs import ALGORITHMS, PRESETS, config_class, make_config, preset  # noqa: E402
from backend.learn.evaluation import FINAL_EVAL_SEED, evaluate  # noqa: E402
from backend.learn.export import load_any_policy  # noqa: E402
from backend.learn.training import run_training  # noqa: E402
from backend.sim import tasks  # noqa: E402
from backend.sim.constants import TASK_NAMES  # noqa: E402
from backend.sim.env import Simulation  # noqa: E402
from backend.sim.replay import replay  # noqa: E402
from backend.sim.sampler import batch_envs, make_sampler  # noqa: E402
from backend.store.formats import read_dapg  # noqa: E402

EXPERT_DEMO_SEED = 424_242  # initial states of generated expert demos (not the eval states)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algo", choices=ALGORITHMS)
    p.add_argument("--preset", choices=list(PRESETS))
    p.add_argument("--task", choices=TASK_NAMES, required=True)
    p.add_argument("--demos-file", default=None, help="DAPG demo pickle (default for door)")
    p.add_argument("--expert", default=None,
                   help="expert policy for generated demos (default: the released DAPG policy)")
    p.add_argument("--n-demos", type=int, default=None, help="generated expert demos (25; 50 for hammer/pen)")
    p.add_argument("--expert-actions", choices=("mean", "sampled"), default="mean",
                   help="generated expert demos act with the expert's mean action or sample "
                        "from its Gaussian")
    p.add_argument("--replayed", action="store_true",
                   help="train on the demo file's actions re-simulated open-loop from each "
                        "demo's initial state (what `dexstudio demos replay --save` stores), "
                        "instead of the recorded observations")
    p.add_argument("--only-successful", action="store_true",
                   help="keep only the demos that meet the success rule (generated expert "
                        "demos: as rolled out; a demo file: as recorded, or as replayed with "
                        "--replayed)")
    p.add_argument("--iterations", type=int, default=None, help="iterations (epochs for bc)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--final-episodes", type=int, default=100,
                   help="episodes of the final deterministic evaluation")
    p.add_argument("--envs", type=positive_int, default=None, help=ENVS_HELP)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=None, help="JSON file for the curve and history")
    args = p.parse_args(argv)
    if not args.algo and not args.preset:
        p.error("give --algo or --preset")
    return args


def build_config(args: argparse.Namespace) -> tuple[str, Any]:
    if args.preset:
        algo, cfg = preset(args.preset)
        if args.algo and args.algo != algo:
            raise SystemExit(f"--preset {args.preset!r} is {algo!r}, not {args.algo!r}")
    else:
        algo, cfg = args.algo, make_config(args.algo)
    changes = config_class(algo).parse_overrides(args.overrides)
    changes["seed"] = args.seed
    if args.iterations is not None:
        changes["epochs" if algo == "bc" else "iterations"] = args.iterations
    return algo, cfg.replace(**changes)


def demonstrations(args: argparse.Namespace, task: Any, sampler: Any, algo: str) -> tuple[list, str]:
    if algo == "npg":
        return [], "none"
    if args.demos_file or (args.task == "door" and not args.expert):
        path = Path(args.demos_file) if args.demos_file else DAPG_DATA / "door-v0_demos.pickle"
        demos = [d.trajectory for d in read_dapg(path.read_bytes(), args.task)]
        source = f"file:{path.name}"
        if args.replayed:
            sim = Simulation(task)
            demos = [replay(task, d, sim) for d in demos]
            source += ":replayed"
        if not args.only_successful:
            return demos, source
        # The recorded success, as the store judges an import (its `success` demo selector):
        # the task's per-step goal recomputed from the file's own observations (for replays,
        # the goals this simulator reported).
        kept = [d for d in demos
                if (goals := d.goal_achieved if args.replayed
                    else task.goals_from_observations(d.observations)) is not None
                and task.episode_success(goals)]
        if not kept:
            raise SystemExit(f"--only-successful: none of the {len(demos)} demos in {path} "
                             "meets the success rule (or the task cannot tell from observations)")
        logging.info("kept the %d of %d demos in %s that succeed %s", len(kept), len(demos),
                     path.name, "when replayed" if args.replayed else "as recorded")
        return kept, f"{source}:{len(kept)}of{len(demos)}successful"
    if args.replayed:
        raise SystemExit("--replayed re-simulates a demo file (--demos-file, or door's human "
                         "demos); generated expert demos already come from this simulator")
    expert_path = Path(args.expert) if args.expert else DAPG_DATA / "policies" / f"{args.task}-v0.pickle"
    expert = load_any_policy(expert_path, obs_dim=task.obs_dim, act_dim=task.act_dim)
    n = args.n_demos or (50 if args.task in ("hammer", "pen") else 25)
    # With --only-successful, roll out 3n episodes and keep the first n successful ones.
    rolled = sampler.sample(expert.snapshot(), 3 * n if args.only_successful else n,
                            seed=EXPERT_DEMO_SEED, deterministic=args.expert_actions == "mean",
                            record_state=False)
    if args.only_successful:
        rolled = [d for d in rolled if task.episode_success(d.goal_achieved)]
    demos = rolled[:n]
    if len(demos) < n:
        logging.warning("only %d successful expert demos of the %d asked for", len(demos), n)
    ok = sum(task.episode_success(d.goal_achieved) for d in demos)
    logging.info("generated %d expert demos from %s (%d successful)", len(demos),
                 expert_path.name, ok)
    return demos, f"expert:{expert_path.name}:{args.expert_actions}:{len(demos)}:{ok}ok"


def first_to_90(history: list[dict[str, Any]], key: str, suffix: str) -> dict[str, Any]:
    """`iterations_to_90<suffix>` and `minutes_to_90<suffix>`: the first iteration whose
    `key` reached 0.9 and the wall-clock by then (both None if none did)."""
    hit = next((m for m in history if (m.get(key) or 0.0) >= 0.9), None)
    return {f"iterations_to_90{suffix}": None if hit is None else hit["iteration"],
            f"minutes_to_90{suffix}": None if hit is None else round(hit["wall_time_s"] / 60.0, 2)}


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    args = parse_args(argv)
    algo, cfg = build_config(args)
    task = tasks.load(args.task)
    sampler = make_sampler(task, "threaded", n_envs=batch_envs(
        args.threads, args.envs, getattr(cfg, "trajectories", None)), n_threads=args.threads)
    start = time.perf_counter()
    history: list[dict[str, Any]] = []

    def progress(metrics: dict[str, Any]) -> None:
        history.append(metrics)
        print(f"iter {metrics['iteration']:>4}  success {metrics['success_rate']:.3f}  "
              f"train {metrics['train_success_rate'] if metrics['train_success_rate'] is not None else '-'}  "
              f"return {metrics['return_mean'] if metrics['return_mean'] is not None else '-'}  "
              f"t {metrics['wall_time_s']:.0f}s", flush=True)

    try:
        demos, demo_source = demonstrations(args, task, sampler, algo)
        result = run_training(algo, cfg, task, demos, sampler, progress=progress)
        final = evaluate(result.policy, task, sampler, args.final_episodes, seed=FINAL_EVAL_SEED)
    finally:
        sampler.close()
    curve = [m["success_rate"] for m in history]
    # The training batch's success (the sampling policy, `trajectories` episodes from fresh
    # initial states): on door the mean action can trail it by up to 0.5 mid-run, where the
    # trained policy uses its exploration noise to push the door past the success angle.
    # mjrl's DAPG logs this one as `success_rate` (train_from_paths → evaluate_success(paths));
    # its mean-action evaluation logged only a return until later versions added
    # `eval_success`, so which of the two the paper's curves show is not certain.
    sampled = [m.get("train_success_rate") for m in history]
    summary = {
        "algo": algo, "task": args.task, "preset": args.preset, "seed": args.seed,
        "demos": demo_source,
        **first_to_90(history, "success_rate", ""),
        "final_success": final.success_rate,
        "initial_success": None if result.initial_metrics is None
        else result.initial_metrics["success_rate"],
        "total_minutes": round((time.perf_counter() - start) / 60.0, 2),
        "curve": curve,
        **first_to_90(history, "train_success_rate", "_sampled"),
        "sampled_curve": sampled,
    }
    out = Path(args.out) if args.out else (
        REPO / "benchmarks" / "results"
        / f"learning-{algo}-{args.task}-{(args.preset or algo).replace(' ', '').replace('+', '-')}"
          f"-seed{args.seed}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**summary, "config": cfg.to_dict(), "history": history}, indent=1))
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
