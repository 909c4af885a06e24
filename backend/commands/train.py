"""`dexstudio train` (a training run in the foreground) and `dexstudio eval` (success rate of a
policy file).

train: config from the algorithm's defaults (or a preset), `--set key=value` overrides,
demonstrations from the store (`--demos SELECTOR`, default every demo of the task) or a DAPG
pickle (`--demos-file`); writes a run folder (config.json, metrics.jsonl, checkpoint.pt,
policy.pt, policy.ts); one line per iteration on stdout, a progress bar on stderr when it is a
terminal, and last a JSON line with the final metrics. `--resume DIR` continues a run folder.
`--fixed-reward-of RUN` trains NPG from scratch on the frozen learned reward of a stored
AIRL/GAIL run instead (thesis 5.7), recorded in the database like a worker's fixed-reward run.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import Any

from backend.commands import (
    ENVS_HELP,
    CommandError,
    add_task_set,
    load_task,
    positive_int,
    progress_bar,
    say,
    settings_from,
    task_settings,
    threaded_sampler,
)
from backend.commands import fmt_value as _fmt

log = logging.getLogger(__name__)


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    from backend.learn.configs import ALGORITHMS, PRESETS
    from backend.sim.constants import TASK_NAMES

    p = subparsers.add_parser("train", parents=[common], help="train a policy (foreground)",
                              description="Train BC, NPG, DAPG, AIRL or GAIL on a task.")
    p.add_argument("--algo", choices=ALGORITHMS, help="algorithm (or give --preset)")
    p.add_argument("--preset", choices=list(PRESETS), help="named experiment set-up (sets --algo)")
    p.add_argument("--task", choices=TASK_NAMES, help="task (required unless --resume)")
    p.add_argument("--demos", default=None, metavar="SELECTOR",
                   help="stored demos: ids:1,2,3 | tag:NAME | source:policy | success "
                        "(default: every demo of the task)")
    p.add_argument("--demos-file", default=None, metavar="PICKLE",
                   help="read demos from a DAPG demo pickle instead of the store")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override (repeatable), e.g. --set step_size=0.05")
    add_task_set(p, "task setting (repeatable; a run's task_overrides), e.g. --task-set "
                    "control=velocity to train on velocity-control demos")
    p.add_argument("--seed", type=int, default=None, help="run seed (default: the config's, 0)")
    p.add_argument("--iterations", type=int, default=None,
                   help="iterations (epochs for bc)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="run folder (default: <artifacts>/runs/<algo>-<task>-seed<S>-<time>)")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR")
    p.add_argument("--sampler", choices=("threaded", "serial"), default="threaded")
    p.add_argument("--envs", type=positive_int, default=None, help=ENVS_HELP)
    p.add_argument("--name", default="", help="name of the run on the dashboard")
    p.add_argument("--tag", dest="tags", action="append", default=[], metavar="TAG",
                   help="tag of the run on the dashboard (repeatable)")
    p.add_argument("--no-record", action="store_true",
                   help="do not record the run in the database (the dashboard will not show it)")
    p.add_argument("--fixed-reward-of", type=int, default=None, metavar="RUN_ID",
                   help="train NPG from scratch on the frozen learned reward of this finished "
                        "AIRL/GAIL run (thesis 5.7, Table 5.1; default 10 iterations)")
    p.add_argument("--reward-iteration", type=int, default=None, metavar="K",
                   help="with --fixed-reward-of: the source run's checkpoint iteration "
                        "(default: its last)")
    p.set_defaults(func=cmd_train)

    e = subparsers.add_parser("eval", parents=[common], help="success rate of a policy",
                              description="Evaluate a policy (.pt or DAPG pickle), or a run "
                                          "folder's last checkpoint, on a task from fixed "
                                          "seeded initial states. The benchmarks' final "
                                          "evaluation is --episodes 100 --seed 7777777.")
    e.add_argument("policy", metavar="POLICY_OR_RUN_DIR",
                   help="policy file (.pt from DexStudio, or an mjrl/DAPG pickle), or a run "
                        "folder (train --out DIR): its checkpoint.pt, in the run's task and "
                        "task settings, with the run's own per-iteration evaluations summarised")
    e.add_argument("--task", choices=TASK_NAMES, default=None,
                   help="the task (required for a policy file; a run folder names its own)")
    e.add_argument("--policy-of", choices=("last", "best"), default="last",
                   help="a run folder: its last checkpoint's policy (default) or the best one "
                        "by the run's own per-iteration evaluations (on other initial states "
                        "than the default --seed's: a validation pick, then a test)")
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--seed", type=int, default=0, help="seed of the initial states")
    e.add_argument("--sampled", action="store_true",
                   help="also evaluate with sampled actions (default: mean action only)")
    add_task_set(e, "task setting the policy was trained with, e.g. control=velocity")
    e.add_argument("--envs", type=positive_int, default=None, help=ENVS_HELP)
    e.set_defaults(func=cmd_eval)


# ============================================================================ helpers
def _json_value(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def load_demos(args: argparse.Namespace, task: str, algo: str, control: str = "position"
               ) -> tuple[list, dict[str, Any]]:
    """Demonstrations for a run on the `control`-control MDP of `task`: (trajectories,
    description for config.json)."""
    if args.demos_file:
        from backend.store.formats import FormatError, read_dapg

        try:
            demos = [d.trajectory for d in read_dapg(Path(args.demos_file).read_bytes(), task)]
        except (OSError, FormatError) as exc:
            raise CommandError(f"cannot read demos from {args.demos_file}: {exc}") from exc
        return demos, {"file": str(args.demos_file), "count": len(demos)}
    if algo == "npg" and args.demos is None:
        return [], {"count": 0}
    try:
        from backend.store import NotFound, Store
    except ImportError as exc:
        raise CommandError(f"the demo store is not available ({exc}); use --demos-file") from exc
    store = Store.open(settings_from(args).db)
    try:
        selector = store.datasets.pin(args.demos)  # a dataset's latest version, named
        ids = store.demos.select(task, selector, control=control)
    except (ValueError, NotFound) as exc:
        raise CommandError(f"--demos {args.demos!r}: {exc}") from exc
    if not ids:
        raise CommandError(f"no stored {control}-control demos of task {task!r} match "
                           f"{args.demos or 'all'!r}; record some, `dexstudio demos generate`, "
                           "or use --demos-file")
    return store.demos.load_many(ids), {"selector": selector, "ids": list(ids)}


# ============================================================================ train
def cmd_train(args: argparse.Namespace) -> int:
    if args.fixed_reward_of is not None:
        return cmd_train_fixed_reward(args)
    if args.reward_iteration is not None:
        raise CommandError("--reward-iteration goes with --fixed-reward-of")
    from backend.learn.configs import ConfigError, config_class, make_config, preset
    from backend.learn.export import export_torchscript, save_policy
    from backend.learn.state import TrainingState
    from backend.learn.training import run_training
    from backend.sim.sampler import make_sampler
    from workers.executor import RunCancelled

    resume_state = None
    if args.resume:
        if (args.overrides or args.algo or args.preset or args.iterations is not None
                or args.task_overrides):
            raise CommandError("--resume continues a run with its stored config; do not combine "
                               "it with --algo, --preset, --set, --task-set or --iterations")
        run_dir = Path(args.resume)
        ckpt = run_dir / "checkpoint.pt"
        if not ckpt.is_file():
            raise CommandError(f"--resume: {ckpt} does not exist")
        try:
            resume_state = TrainingState.load(ckpt)
        except (ValueError, RuntimeError) as exc:  # torch.load raises RuntimeError on junk
            raise CommandError(f"--resume: {ckpt} is not a training checkpoint ({exc})") from exc
        algo, cfg, task_name = resume_state.algo, resume_state.algo_config(), resume_state.task
        meta = json.loads((run_dir / "config.json").read_text())
        task_overrides = dict(meta.get("task_overrides", {}))
        preset_name = meta.get("preset")
        if args.db is None and meta.get("db"):
            # The run's demos (and its record) are in the database it started in, not in
            # whatever the default is where it is resumed.
            args.db = meta["db"]
            print(f"resuming with the run's database {args.db} (--db to use another)",
                  file=sys.stderr)
        demo_args = argparse.Namespace(**{**vars(args), "demos": meta["demos"].get("selector"),
                                          "demos_file": meta["demos"].get("file")})
        if "ids" in meta["demos"]:
            demo_args.demos = "ids:" + ",".join(str(i) for i in meta["demos"]["ids"])
    else:
        if not args.task:
            raise CommandError("--task is required")
        task_name = args.task
        task_overrides = task_settings(args.task_overrides)
        preset_name = args.preset
        try:
            if args.preset:
                algo, cfg = preset(args.preset)
                if args.algo and args.algo != algo:
                    raise CommandError(f"--preset {args.preset!r} is algorithm {algo!r}, not {args.algo!r}")
            elif args.algo:
                algo, cfg = args.algo, make_config(args.algo)
            else:
                raise CommandError("give --algo or --preset")
            changes = config_class(algo).parse_overrides(args.overrides)
            if args.seed is not None:
                changes["seed"] = args.seed
            if args.iterations is not None:
                changes["epochs" if algo == "bc" else "iterations"] = args.iterations
            cfg = cfg.replace(**changes)
        except ConfigError as exc:
            raise CommandError(str(exc)) from exc
        run_dir = Path(args.out) if args.out else (
            settings_from(args).artifacts_dir / "runs"
            / f"{algo}-{task_name}-seed{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}")
        demo_args = args

    task = load_task(task_name, task_overrides)
    demos, demo_info = load_demos(demo_args, task_name, algo, task.config.control)
    run_dir.mkdir(parents=True, exist_ok=True)
    if resume_state is None:
        (run_dir / "config.json").write_text(json.dumps(
            {"algo": algo, "preset": preset_name, "task": task_name,
             "task_overrides": task_overrides, "config": cfg.to_dict(), "demos": demo_info,
             "db": str(Path(settings_from(args).db).resolve())}, indent=2))
    total = cfg.epochs if algo == "bc" else cfg.iterations
    bar = progress_bar(total, f"{algo} {task_name}", "iteration" if algo != "bc" else "epoch")
    metrics_file = (run_dir / "metrics.jsonl").open("a")

    def progress(metrics: dict[str, Any]) -> None:
        metrics_file.write(json.dumps({k: _json_value(v) for k, v in metrics.items()}) + "\n")
        metrics_file.flush()
        line = (f"iter {metrics['iteration']:>4}  success {_fmt(metrics['success_rate'])}  "
                f"return {_fmt(metrics['return_mean'])}  kl {_fmt(metrics['kl'])}  "
                f"disc {_fmt(metrics['disc_loss'])}  t {metrics['wall_time_s']:.0f}s")
        say(line)
        bar.update(int(metrics["iteration"]) - bar.n)
        bar.set_postfix_str(f"success {_fmt(metrics['success_rate'])}")

    record = None if args.no_record else _record(args, algo, task_name, task_overrides, cfg,
                                                    task, demos, demo_info, run_dir,
                                                    resume_state, preset_name)

    def recorded_progress(metrics: dict[str, Any]) -> None:
        progress(metrics)
        if record is not None:
            record.metric(metrics)  # raises RunCancelled when cancelled on the dashboard

    def checkpoint(state: TrainingState) -> None:
        data = state.to_bytes()
        state.save(run_dir / "checkpoint.pt", data)
        if record is not None:
            record.checkpoint(state, data)

    sampler = (make_sampler(task, "serial") if args.sampler == "serial" else
               threaded_sampler(task, args, getattr(cfg, "trajectories", None)))
    status, error, result = "failed", None, None
    try:
        result = run_training(algo, cfg, task, demos, sampler, progress=recorded_progress,
                              checkpoint=checkpoint, resume_from=resume_state)
        status = "succeeded"
    except ValueError as exc:
        error = str(exc)
        raise CommandError(str(exc)) from exc
    except BaseException as exc:
        if isinstance(exc, RunCancelled):
            status = "cancelled"
            print(f"run {record.id if record else ''} cancelled on the dashboard; "
                  f"the last checkpoint is in {run_dir}", file=sys.stderr)
            return 3
        if isinstance(exc, KeyboardInterrupt):
            status = "cancelled"
        else:
            error = f"{type(exc).__name__}: {exc}"[:500]
        raise
    finally:
        bar.close()
        metrics_file.close()
        sampler.close()
        if record is not None:
            record.end(status, None if result is None else result.state, error)
    policy_path = save_policy(result.policy, run_dir / "policy.pt", task=task_name,
                              metadata={"algo": algo, "config": cfg.to_dict()})
    export_torchscript(result.policy, run_dir / "policy.ts")
    final = {k: _json_value(v) for k, v in result.final.items()}
    if algo == "bc" and final.get("success_rate") == 0:
        # The quickstart's first run ends here: 0 % is what BC gets from a few demos (and
        # from human-like ones, as D4RL's relocate-human BC), not a broken install.
        print(f"note: BC on {len(demos)} demo(s) reached 0 % success; that is expected with few "
              "or human-like demos (docs/demonstrating.md). DAPG (--algo dapg), which adds "
              "the task's reward, trains on them.", file=sys.stderr)
    print(json.dumps({"algo": algo, "task": task_name, "seed": cfg.seed, **final,
                      "run_dir": str(run_dir), "policy": str(policy_path),
                      "run_id": None if record is None else record.id}))
    return 0


def _record(args: argparse.Namespace, algo: str, task_name: str,
            task_overrides: dict[str, Any], cfg: Any, task: Any, demos: list[Any],
            demo_info: dict[str, Any], run_dir: Path, resume_state: Any,
            preset: str | None = None) -> Any:
    """The run's record in the database (`--no-record` skips it): on the dashboard at once,
    with its curves, policies and status, like a worker's run."""
    from backend.store import RunSpec, Store
    from backend.store.demos import DemoValidationError
    from workers.executor import ForegroundRecord

    spec = RunSpec(algo=algo, task=task_name, config=cfg.to_dict(), seed=cfg.seed, preset=preset,
                   demo_ids=list(demo_info.get("ids", [])),
                   iterations=int(cfg.epochs if algo == "bc" else cfg.iterations),
                   group_id=f"cli-{run_dir.name}"[:64], demo_selector=demo_info.get("selector"),
                   task_overrides=dict(task_overrides), name=args.name or run_dir.name, owner="cli", tags=list(args.tags),
                   notes=f"dexstudio train in the foreground; run folder {run_dir}")
    store = Store.open(settings_from(args).db)
    try:
        record = ForegroundRecord(store, spec, task, demos, close_store=True)
    except DemoValidationError as exc:
        store.close()
        raise CommandError(f"--tag: {exc}") from exc
    if resume_state is not None:
        record.backfill(resume_state.history)
    print(f"recording as run {record.id} (see it on the dashboard; --no-record to skip)",
          file=sys.stderr, flush=True)
    return record


# ============================================================================ fixed reward
def cmd_train_fixed_reward(args: argparse.Namespace) -> int:
    """NPG from scratch on a stored run's frozen learned reward, in the foreground, recorded
    as a fixed-reward run (the same validation as `POST /api/runs/{id}/fixed-reward`)."""
    from backend.api.routes.runs import fixed_reward_specs
    from backend.api.schemas import FixedRewardCreate
    from backend.commands.experiments import api_call
    from backend.core.figures import best_mean_return, fixed_reward_figure
    from backend.learn.configs import ConfigError, NPGConfig, make_config
    from backend.learn.fixed_reward import FrozenReward
    from backend.learn.training import run_training
    from backend.sim import tasks
    from backend.store import NotFound, Store
    from workers.executor import ForegroundRecord, RunCancelled

    if args.resume or args.preset or args.demos or args.demos_file or args.no_record or (
            args.algo not in (None, "npg")) or args.task_overrides:
        raise CommandError("--fixed-reward-of trains NPG on a stored run's reward (in its "
                           "task's MDP) and records it; do not combine it with --resume, "
                           "--preset, --algo (other than npg), --demos, --demos-file, "
                           "--task-set or --no-record")
    try:
        overrides = NPGConfig.parse_overrides(args.overrides)
    except ConfigError as exc:
        raise CommandError(str(exc)) from exc
    store = Store.open(settings_from(args).db)
    try:
        source = store.runs.get(args.fixed_reward_of)
        body = FixedRewardCreate(iteration=args.reward_iteration,
                                 iterations=args.iterations or 10,
                                 seeds=[args.seed or 0], config=overrides, name=args.name,
                                 tags=list(args.tags))
        (spec,) = api_call(fixed_reward_specs, source, body, store, "cli")
        kind, data, _ = store.runs.reward_source(source.id, args.reward_iteration)
    except NotFound as exc:
        store.close()
        raise CommandError(str(exc)) from exc
    except BaseException:
        store.close()
        raise
    reward = FrozenReward.load(kind, data)
    spec.reward_of = {"run_id": source.id, "requested_iteration": args.reward_iteration,
                      **reward.summary(), "source_name": source.name,
                      "source_preset": source.preset, "source_variant": source.variant}
    spec.notes = "dexstudio train --fixed-reward-of in the foreground"
    cfg = make_config("npg", spec.config)
    task = tasks.load(spec.task, **spec.task_overrides)
    record = ForegroundRecord(store, spec, task, [], close_store=True)
    record.publisher.put("fixed_reward", reward.iteration, reward.to_bytes(), spec.reward_of)
    say(f"run {record.id}: NPG from scratch on {reward.describe()} of run {source.id}")
    sampler = threaded_sampler(task, args, cfg.trajectories)

    def progress(metrics: dict[str, Any]) -> None:
        say(f"iter {metrics['iteration']:>4}  true return {_fmt(metrics['return_mean'])}  "
            f"success {_fmt(metrics['success_rate'])}  learned {_fmt(metrics['learned_reward_mean'])}")
        record.metric(metrics)

    status, error, result = "failed", None, None
    try:
        result = run_training("npg", cfg, task, [], sampler, progress=progress,
                              checkpoint=lambda state: record.checkpoint(state, state.to_bytes()),
                              frozen_reward=reward)
        status = "succeeded"
    except RunCancelled:
        status = "cancelled"
        return 3
    except BaseException as exc:
        status = "cancelled" if isinstance(exc, KeyboardInterrupt) else "failed"
        error = f"{type(exc).__name__}: {exc}"[:500]
        raise
    finally:
        sampler.close()
        record.end(status, None if result is None else result.state, error)
    returns = [m["return_mean"] for m in result.history]
    print(json.dumps({"run_id": record.id, "source_run_id": source.id,
                      "reward_iteration": reward.iteration, "reward": reward.describe(),
                      "seed": cfg.seed, "iterations": cfg.iterations,
                      "table_5_1_figure": fixed_reward_figure(result.history),
                      "true_return_max": best_mean_return(result.history),
                      "true_return_last": returns[-1],
                      "success_max": max(m["success_rate"] for m in result.history)}))
    return 0


# ============================================================================ eval
def cmd_eval(args: argparse.Namespace) -> int:
    from backend.learn.evaluation import evaluate
    from backend.learn.export import PolicyFileError, load_any_policy
    from backend.learn.mjrl_import import MjrlImportError, UnsafePickleError

    if args.episodes < 1:
        raise CommandError(f"--episodes must be >= 1, got {args.episodes}")
    run: dict[str, Any] = {}
    if Path(args.policy).is_dir():
        task, policy, run = _run_folder_policy(args)
    else:
        if args.task is None:
            raise CommandError(f"--task is required to evaluate the policy file {args.policy}")
        task = load_task(args.task, task_settings(args.task_overrides))
        try:
            policy = load_any_policy(args.policy, obs_dim=task.obs_dim, act_dim=task.act_dim)
        except (PolicyFileError, MjrlImportError, UnsafePickleError, OSError) as exc:
            raise CommandError(f"cannot load policy {args.policy}: {exc}") from exc
    sampler = threaded_sampler(task, args, args.episodes)
    try:
        det = evaluate(policy, task, sampler, args.episodes, seed=args.seed)
        out: dict[str, Any] = {"success_rate": det.success_rate, "return_mean": det.return_mean,
                               "episodes": args.episodes, "seed": args.seed, "task": task.name,
                               **run}
        print(f"mean action: success {det.success_rate:.3f}, return {det.return_mean:.1f}")
        if args.sampled:
            sto = evaluate(policy, task, sampler, args.episodes, seed=args.seed,
                           deterministic=False)
            out.update(success_rate_sampled=sto.success_rate, return_mean_sampled=sto.return_mean)
            print(f"sampled:     success {sto.success_rate:.3f}, return {sto.return_mean:.1f}")
    finally:
        sampler.close()
    print(json.dumps(out))
    return 0


def _run_folder_policy(args: argparse.Namespace) -> tuple[Any, Any, dict[str, Any]]:
    """(task, policy, what the run says of itself) of a run folder's last checkpoint."""
    from backend.learn.evaluation import history_summary
    from backend.learn.state import TrainingState
    from backend.learn.training import policy_from_state

    folder = Path(args.policy)
    checkpoint = folder / "checkpoint.pt"
    if not checkpoint.is_file():
        raise CommandError(f"{folder} is a folder without checkpoint.pt: not a run folder")
    try:
        state = TrainingState.load(checkpoint)
    except Exception as exc:  # a damaged or foreign file: say which
        raise CommandError(f"cannot read {checkpoint}: {exc}") from exc
    if args.task is not None and args.task != state.task:
        raise CommandError(f"--task {args.task}: the run in {folder} trained on {state.task}")
    meta = folder / "config.json"
    overrides = dict(json.loads(meta.read_text()).get("task_overrides", {})) if meta.is_file() else {}
    overrides.update(task_settings(args.task_overrides))
    task = load_task(state.task, overrides)
    summary = {"run_dir": str(folder), "algo": state.algo, "checkpoint_iteration": state.iteration,
               **history_summary(state.history), "policy_of": args.policy_of}
    if args.policy_of == "best":
        if not state.best or "policy" not in state.best:
            raise CommandError(f"the run in {folder} kept no best policy (its evaluations "
                               "never succeeded, or it ran without eval_episodes)")
        summary["policy_iteration"] = int(state.best["iteration"])
        return task, state.policy_module(state.best["policy"]), summary
    summary["policy_iteration"] = state.iteration
    return task, policy_from_state(state), summary
