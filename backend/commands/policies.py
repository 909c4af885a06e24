"""`dexstudio policies import-dapg | export` and `dexstudio demos generate`.

import-dapg converts a released DAPG (mjrl) policy pickle, read with the restricted unpickler,
into our policy file; export writes the policy's mean action as ONNX, torch.export and/or
TorchScript (backend/learn/export.py's PORTABLE_FORMATS); `demos generate` (registered into the `demos`
group by `backend.commands.demos` through `register_generate`) rolls a policy out and stores
the episodes as demonstrations with source `policy`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from backend.commands import (
    ENVS_HELP,
    CommandError,
    add_task_set,
    load_policy_file,
    load_task,
    positive_int,
    settings_from,
    task_settings,
    threaded_sampler,
)

# `policies export` flags: PORTABLE_FORMATS key → (flag, help). Not read from PORTABLE_FORMATS
# itself: that would import torch to build the parser of every command.
EXPORT_FLAGS = {
    "onnx": ("--onnx", "ONNX file to write (input `observation`, output `action`; onnxruntime)"),
    "torch_export": ("--torch-export", "torch.export program (.pt2) to write "
                                       "(torch.export.load(f).module())"),
    "torchscript": ("--torchscript", "TorchScript file to write (torch.jit.load; deprecated by "
                                     "torch)"),
}


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    from backend.sim.constants import TASK_NAMES

    p = subparsers.add_parser("policies", help="import and export policies")
    sub = p.add_subparsers(dest="policies_command", metavar="ACTION", required=True)

    imp = sub.add_parser("import-dapg", parents=[common],
                         help="convert a released DAPG/mjrl policy pickle (restricted unpickler)")
    imp.add_argument("file", help="mjrl policy pickle, e.g. relocate-v0.pickle")
    imp.add_argument("--task", choices=TASK_NAMES, required=True)
    imp.add_argument("-o", "--output", required=True, metavar="POLICY", help="policy .pt to write")
    imp.add_argument("--torchscript", default=None, metavar="FILE",
                     help="also write TorchScript (mean action)")
    imp.set_defaults(func=cmd_import_dapg)

    exp = sub.add_parser(
        "export", parents=[common], help="write a policy's mean action as ONNX / torch.export / "
                                         "TorchScript",
        description="Write the policy's mean action (normalisation included; (B, obs_dim) "
                    "float32 in, (B, act_dim) float32 out) in one or more portable formats, "
                    "each loadable without DexStudio.")
    exp.add_argument("policy", help="policy .pt (or mjrl pickle)")
    for flag, what in EXPORT_FLAGS.values():
        exp.add_argument(flag, default=None, metavar="FILE", help=what)
    exp.add_argument("--task", choices=TASK_NAMES, default=None,
                     help="check that the policy fits this task; recorded in the ONNX metadata")
    add_task_set(exp, "task setting the policy was trained with, e.g. control=velocity")
    exp.set_defaults(func=cmd_export)


def register_generate(demos_subparsers: argparse._SubParsersAction,
                      common: argparse.ArgumentParser) -> None:
    """Add `generate` to the `demos` command group."""
    from backend.sim.constants import TASK_NAMES

    g = demos_subparsers.add_parser("generate", parents=[common],
                                    help="store expert demos rolled out from a policy",
                                    description="Roll a policy out and store the episodes as "
                                                "demonstrations (source 'policy').")
    g.add_argument("--task", choices=TASK_NAMES, required=True)
    g.add_argument("--policy", required=True, help="policy .pt or mjrl/DAPG pickle")
    g.add_argument("--episodes", type=int, required=True)
    g.add_argument("--seed", type=int, default=0, help="seed of the initial states (and noise)")
    g.add_argument("--sampled", action="store_true", help="sample actions (default: mean action)")
    g.add_argument("--successful-only", action="store_true",
                   help="store only the episodes that meet the task's success rule")
    g.add_argument("--demonstrator", default=None, help="demonstrator name (default: policy file)")
    g.add_argument("--envs", type=positive_int, default=None, help=ENVS_HELP)
    add_task_set(g, "task setting the policy acts in, e.g. control=velocity (the stored "
                    "demos then have that control mode)")
    g.set_defaults(func=cmd_generate)


def cmd_import_dapg(args: argparse.Namespace) -> int:
    from backend.learn.export import export_torchscript, save_policy
    from backend.learn.mjrl_import import MjrlImportError, UnsafePickleError, import_mjrl_policy
    from backend.sim import tasks

    task = tasks.load(args.task)
    try:
        policy = import_mjrl_policy(args.file, obs_dim=task.obs_dim, act_dim=task.act_dim)
    except (MjrlImportError, UnsafePickleError, OSError) as exc:
        raise CommandError(f"cannot import {args.file}: {exc}") from exc
    out = save_policy(policy, args.output, task=args.task,
                      metadata={"source": "dapg-mjrl", "file": Path(args.file).name})
    result = {"policy": str(out), "task": args.task, "hidden": list(policy.hidden)}
    if args.torchscript:
        result["torchscript"] = str(export_torchscript(policy, args.torchscript))
    print(f"imported {args.file} → {out}")
    print(json.dumps(result))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from backend.learn.export import export_policy

    outputs = {fmt: getattr(args, fmt) for fmt in EXPORT_FLAGS if getattr(args, fmt)}
    if not outputs:
        raise CommandError("nothing to write: give at least one of "
                           + ", ".join(f"{flag} FILE" for flag, _ in EXPORT_FLAGS.values()))
    if args.task_overrides and not args.task:
        raise CommandError("--task-set goes with --task")
    task = load_task(args.task, task_settings(args.task_overrides)) if args.task else None
    policy = load_policy_file(args.policy, task)
    result = {fmt: str(export_policy(policy, path, fmt, task=args.task))
              for fmt, path in outputs.items()}
    print(json.dumps(result))
    return 0


def cmd_generate(args: argparse.Namespace) -> int:
    from backend.store import DemoMeta, Store

    if args.episodes < 1:
        raise CommandError(f"--episodes must be >= 1, got {args.episodes}")
    task = load_task(args.task, task_settings(args.task_overrides))
    policy = load_policy_file(args.policy, task)
    sampler = threaded_sampler(task, args, args.episodes)
    try:
        trajs = sampler.sample(policy.snapshot(), args.episodes, seed=args.seed,
                               deterministic=not args.sampled)
    finally:
        sampler.close()
    successes = [bool(task.episode_success(t.goal_achieved)) for t in trajs]
    keep = [t for t, ok in zip(trajs, successes, strict=True) if ok or not args.successful_only]
    demonstrator = args.demonstrator or f"policy:{Path(args.policy).name}"
    store = Store.open(settings_from(args).db)
    ids = store.demos.add_many([
        (t, DemoMeta(task=args.task, demonstrator=demonstrator, source="policy",
                     control_mode=task.config.control)) for t in keep])
    print(f"stored {len(ids)} of {len(trajs)} episodes ({sum(successes)} successful)")
    print(json.dumps({"ids": list(ids), "episodes": len(trajs), "stored": len(ids),
                      "successful": int(sum(successes)), "task": args.task}))
    return 0
