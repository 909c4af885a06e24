"""Demonstrate → train benchmark (issue 20): do demos recorded through the retargeter train?

The demos are recorded by the product's own path, `dexstudio demonstrate` (the synthetic
demonstrator's keypoints → validation, calibration, base alignment, IK, control, PSO → the
store), into a fresh database; replayed open-loop from their initial states; then BC and the
chosen algorithm are trained on them per seed through `run_training` (what the CLI and the
workers call) and evaluated with the mean action on 100 fixed episodes (benchmarks/learning.py's
final-evaluation states).

    python benchmarks/demos_to_policy.py --task relocate --demonstrator-seed 7 --seeds 0,1,2,3
    python benchmarks/demos_to_policy.py --task relocate --demonstrator-seed 7 --seeds 0 \\
        --iterations 20 --synthetic lift_squeeze_mm=4      # smaller, a firmer-gripping demonstrator
    python benchmarks/demos_to_policy.py --task relocate --demonstrator-seed 8 --seeds 0,1,2 \\
        --algo airl-mask --iterations 150
    python benchmarks/demos_to_policy.py --task door --demonstrator-seed 7 --seeds 0,1,2,3

Every task with a synthetic demonstrator (backend.retarget.task_registry: relocate, door,
hammer, pen) can be recorded and trained on; `--synthetic` takes that task's demonstrator
settings.

`--algo dapg` is DAPG's defaults, `airl-mask` the "AIRL + masking" preset, `airl-rec` the
"AIRL for recordings" preset; BC (its defaults, 5
epochs) runs once, with the first training seed. `iterations_to_90`
is the first iteration whose mean-action evaluation (the config's `eval_episodes` after every
iteration) reached 90%; `final_success` the 100-episode evaluation after the last iteration.
Per-iteration lines go to stdout as they come; the full histories to `--out`.

Last line: {"task", "control", "demonstrator_seed", "demos", "successful_demos",
"replay_successes", "bc_success", "runs": [{"algo", "seed", "iterations_to_90",
"final_success", "minutes"}], "seeds_at_90"}.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from learning import FINAL_EVAL_SEED, first_to_90  # noqa: E402

from backend.cli import main as dexstudio  # noqa: E402
from backend.commands import ENVS_HELP, positive_int  # noqa: E402
from backend.commands.retarget import synthetic_overrides  # noqa: E402
from backend.learn.configs import make_config, preset  # noqa: E402
from backend.learn.evaluation import evaluate  # noqa: E402
from backend.learn.training import run_training  # noqa: E402
from backend.retarget.task_registry import RETARGET_TASKS  # noqa: E402
from backend.sim import tasks  # noqa: E402
from backend.sim.constants import CONTROL_MODES  # noqa: E402
from backend.sim.env import Simulation  # noqa: E402
from backend.sim.replay import replay  # noqa: E402
from backend.sim.sampler import batch_envs, make_sampler  # noqa: E402
from backend.store import Store  # noqa: E402

ALGOS = {"dapg": lambda: ("dapg", make_config("dapg")), "airl-mask": lambda: preset("AIRL + masking"),
         "airl-rec": lambda: preset("AIRL for recordings")}


def seed_list(text: str) -> list[int]:
    """argparse type for `--seeds 0,1,2,3`: distinct non-negative integers."""
    try:
        seeds = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"expected distinct non-negative seeds, got {text!r}")
    return seeds


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", choices=list(RETARGET_TASKS), required=True,
                   help="task (one with a synthetic demonstrator)")
    p.add_argument("--demonstrator-seed", type=int, required=True,
                   help="`dexstudio demonstrate --seed`: the demonstrator's hand and the scenes")
    p.add_argument("--seeds", type=seed_list, default=[0, 1, 2, 3], help="training seeds, e.g. 0,1,2,3")
    p.add_argument("--control", choices=CONTROL_MODES, default="position",
                   help="the recording's control mode and the MDP trained in (thesis 5.1: "
                        "velocity servos, the observation adds the hand's joint velocities)")
    p.add_argument("--algo", choices=list(ALGOS), default="dapg")
    p.add_argument("--episodes", type=positive_int, default=25, help="demos to record")
    p.add_argument("--iterations", type=positive_int, default=100)
    p.add_argument("--pso", choices=("on", "off"), default="on")
    p.add_argument("--noise-mm", type=float, default=6.0)
    p.add_argument("--target-rate-cutoff-hz", type=float, default=None, metavar="HZ",
                   help="`dexstudio demonstrate --target-rate-cutoff-hz` (default: the "
                        "retargeter's, 0: unfiltered; e.g. 3 for the low-passed command)")
    p.add_argument("--synthetic", action="append", default=[], metavar="KEY=VALUE",
                   help="demonstrator setting override, passed to `dexstudio demonstrate`")
    p.add_argument("--demos", choices=("all", "success"), default="all",
                   help="train on every recorded demo or on the successful ones")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override of the chosen algorithm (repeatable)")
    p.add_argument("--db", default=None, help="database for the demos (default: a temporary one)")
    p.add_argument("--final-episodes", type=positive_int, default=100)
    p.add_argument("--envs", type=positive_int, default=None, help=ENVS_HELP)
    p.add_argument("--threads", type=positive_int, default=2)
    p.add_argument("--out", default=None, help="JSON file for the histories")
    args = p.parse_args(argv)
    if args.noise_mm < 0:
        p.error(f"argument --noise-mm: must be >= 0, got {args.noise_mm}")
    try:
        synthetic_overrides(args.synthetic, RETARGET_TASKS[args.task].synthetic_config)
    except ValueError as exc:
        p.error(str(exc))
    return args


def record(args: argparse.Namespace, db: Path) -> list[int]:
    """`dexstudio demonstrate` into `db`; returns the stored demo ids."""
    argv = ["demonstrate", "--db", str(db), "--task", args.task, "--episodes", str(args.episodes),
            "--pso", args.pso, "--control", args.control, "--noise-mm", str(args.noise_mm),
            "--seed", str(args.demonstrator_seed)]
    for pair in args.synthetic:
        argv += ["--synthetic", pair]
    if args.target_rate_cutoff_hz is not None:
        argv += ["--target-rate-cutoff-hz", str(args.target_rate_cutoff_hz)]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = dexstudio(argv)
    lines = out.getvalue().strip().splitlines()
    print("\n".join(lines[:-1]), flush=True)
    if code != 0:
        raise SystemExit(f"dexstudio demonstrate failed ({code}): {lines[-1] if lines else ''}")
    return list(json.loads(lines[-1])["ids"])


def train_and_evaluate(algo: str, cfg: Any, task: Any, demos: list, sampler: Any,
                       final_episodes: int) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    start = time.perf_counter()
    history: list[dict[str, Any]] = []

    def progress(metrics: dict[str, Any]) -> None:
        history.append(metrics)
        if algo != "bc":
            print(f"{algo} seed {cfg.seed} iter {metrics['iteration']:>4}  success "
                  f"{metrics['success_rate']:.3f}  train {metrics['train_success_rate']}  "
                  f"return {metrics['return_mean']}  t {metrics['wall_time_s']:.0f}s", flush=True)

    result = run_training(algo, cfg, task, demos, sampler, progress=progress)
    final = evaluate(result.policy, task, sampler, final_episodes, seed=FINAL_EVAL_SEED)
    return {"iterations_to_90": first_to_90(history, "success_rate", "")["iterations_to_90"],
            "final_success": final.success_rate,
            "minutes": round((time.perf_counter() - start) / 60.0, 2)}, history


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    args = parse_args(argv)
    # Velocity control: demos, training and evaluation all in the velocity-control MDP.
    task = tasks.load(args.task, control=args.control)
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(args.db) if args.db else Path(tmp) / "demos.sqlite"
        ids = record(args, db)
        store = Store.open(db)
        try:
            records = {r.id: r for r in store.demos.list(ids=ids)}
            demos = store.demos.load_many(ids)
        finally:
            store.close()
    successful = [d for i, d in zip(ids, demos, strict=True) if records[i].success]
    sim = Simulation(task)
    replay_successes = sum(bool(task.episode_success(replay(task, d, sim).goal_achieved))
                           for d in demos)
    training = successful if args.demos == "success" else demos
    if not training:
        raise SystemExit("--demos success: none of the recorded demos succeeded")
    algo, base_cfg = ALGOS[args.algo]()
    base_cfg = base_cfg.replace(iterations=args.iterations,
                                **type(base_cfg).parse_overrides(args.overrides))
    sampler = make_sampler(task, "threaded", n_envs=batch_envs(
        args.threads, args.envs, base_cfg.trajectories), n_threads=args.threads)
    runs, histories = [], {}
    try:
        bc_cfg = make_config("bc").replace(seed=args.seeds[0], eval_episodes=0)
        bc, _ = train_and_evaluate("bc", bc_cfg, task, training, sampler, args.final_episodes)
        print(f"bc seed {args.seeds[0]}: final success {bc['final_success']:.2f}", flush=True)
        for seed in args.seeds:
            outcome, history = train_and_evaluate(algo, base_cfg.replace(seed=seed), task,
                                                  training, sampler, args.final_episodes)
            runs.append({"algo": args.algo, "seed": seed, **outcome})
            histories[seed] = history
            # A run of four seeds takes hours here: keep what each finished seed measured.
            print(json.dumps({"finished_seed": runs[-1]}), flush=True)
    finally:
        sampler.close()
    summary = {
        "task": args.task, "control": args.control, "demonstrator_seed": args.demonstrator_seed,
        "demos": len(training), "successful_demos": len(successful),
        "replay_successes": replay_successes, "bc_success": bc["final_success"],
        "runs": runs, "seeds_at_90": sum(r["iterations_to_90"] is not None for r in runs),
    }
    out = Path(args.out) if args.out else (
        REPO / "benchmarks" / "results"
        / f"demos_to_policy-{args.algo}-{args.control}-demonstrator{args.demonstrator_seed}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**summary, "args": vars(args),
                               "config": base_cfg.to_dict(), "histories": histories}, indent=1))
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
