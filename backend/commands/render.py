"""`dexstudio render demo ID` and `dexstudio render policy RUN|FILE`: videos without a display.

demo: the stored demo's states (its recorded joint positions from its initial state; a demo
without them is re-simulated from its actions, and the output says so). policy: evaluation
episodes with the mean action from the seeded initial states, of a policy file or of a run's
final policy (by run id: the run's task and task settings). Offscreen through
backend.sim.render; the format follows `--out`'s extension (.webm plays in browsers). Reads
the database, never writes it; a failed render leaves an existing `--out` file as it was.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from backend.commands import (
    ENVS_HELP,
    CommandError,
    add_task_set,
    load_policy_file,
    load_task,
    positive_int,
    settings_from,
    task_settings,
)


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    from backend.sim.constants import TASK_NAMES

    p = subparsers.add_parser("render", help="videos of demos and policies (offscreen)",
                              description="Render a demo or a policy's evaluation episodes "
                                          "to a video file, without a display.")
    sub = p.add_subparsers(dest="render_command", metavar="WHAT", required=True)

    video = argparse.ArgumentParser(add_help=False)
    video.add_argument("--out", "-o", required=True, metavar="FILE",
                       help="video file: .webm (VP8, plays in browsers), .mp4 (MPEG-4 part 2) "
                            "or .avi (MJPEG)")
    video.add_argument("--camera", default=None,
                       help="studio (the studio's default view, default) or a camera of the "
                            "task's MJCF: fixed, vil_camera (pen: also view_1 ... view_5)")
    video.add_argument("--size", default=None, metavar="WxH", help="frame size (default 320x240)")
    video.add_argument("--fps", type=float, default=None,
                       help="frames per second, at most 100 (default 50: every 2nd control step, "
                            "played in real time)")

    d = sub.add_parser("demo", parents=[common, video], help="a stored demonstration")
    d.add_argument("demo_id", type=int, metavar="ID", help="demo id (dexstudio demos list)")
    d.set_defaults(func=cmd_render_demo)

    q = sub.add_parser("policy", parents=[common, video],
                       help="a policy's evaluation episodes (mean action)")
    q.add_argument("policy", metavar="RUN|FILE",
                   help="a run id (its final policy) or a policy file (.pt or mjrl/DAPG pickle)")
    q.add_argument("--task", choices=TASK_NAMES, default=None,
                   help="task (required for a file; a run's own task otherwise)")
    q.add_argument("--episodes", type=positive_int, default=3)
    q.add_argument("--seed", type=int, default=0, help="seed of the initial states")
    q.add_argument("--envs", type=positive_int, default=None, help=ENVS_HELP)
    add_task_set(q, "task setting of a policy file, e.g. control=velocity (a run: its own)")
    q.set_defaults(func=cmd_render_policy)


def _options(args: argparse.Namespace) -> Any:
    from backend.sim.render import RenderOptionError, RenderOptions
    from backend.sim.video import VideoError, video_format

    try:
        video_format(args.out)  # before any work: a bad extension fails at once
        return RenderOptions.from_text(camera=args.camera, size=args.size, fps=args.fps)
    except (RenderOptionError, VideoError) as exc:
        raise CommandError(str(exc)) from exc


def _report(info: dict[str, Any], what: str) -> int:
    print(f"wrote {info['path']}: {what}, {info['frames']} frames {info['width']}x"
          f"{info['height']} at {info['fps']:.4g} fps from camera {info['camera']}")
    print(json.dumps(info))
    return 0


def cmd_render_demo(args: argparse.Namespace) -> int:
    from backend.sim import tasks
    from backend.sim.render import RenderError, render_video
    from backend.sim.video import VideoError
    from backend.store import NotFound, Store

    options = _options(args)
    store = Store.open(settings_from(args).db)
    try:
        record = store.demos.get(args.demo_id)
        traj = store.demos.load(args.demo_id)
    except NotFound as exc:
        raise CommandError(str(exc)) from exc
    finally:
        store.close()
    try:
        task = tasks.load(record.task, control=record.control_mode)  # a replay needs its servos
        info = render_video(task, [traj], Path(args.out), options).to_dict()
    except (RenderError, VideoError) as exc:
        raise CommandError(f"demo {args.demo_id}: {exc}") from exc
    info.update(demo_id=args.demo_id, task=record.task, source=info["sources"][0])
    return _report(info, f"demo {args.demo_id} ({record.task}, {info['source']} states)")


def _run_policy(args: argparse.Namespace) -> tuple[Any, Any, dict[str, Any]]:
    """(task, policy, description) of `run RUN_ID`'s final policy."""
    from backend.learn.export import policy_from_bytes
    from backend.sim import tasks
    from backend.store import NotFound, Store

    run_id = int(args.policy)
    store = Store.open(settings_from(args).db)
    try:
        run = store.runs.get(run_id)
        data, _, iteration = store.runs.get_artifact(run_id, "policy_final")
    except NotFound as exc:
        raise CommandError(f"{args.policy!r} is neither a policy file nor a run with a final "
                           f"policy: {exc}") from exc
    finally:
        store.close()
    if args.task is not None and args.task != run.task:
        raise CommandError(f"--task {args.task} does not match run {run_id}'s task {run.task}")
    task = tasks.load(run.task, **run.task_overrides)
    return task, policy_from_bytes(data), {"run_id": run_id, "iteration": iteration}


def cmd_render_policy(args: argparse.Namespace) -> int:
    from backend.commands import threaded_sampler
    from backend.learn.evaluation import evaluation_video
    from backend.sim.render import RenderError
    from backend.sim.video import VideoError

    options = _options(args)
    if Path(args.policy).is_file():
        if args.task is None:
            raise CommandError(f"--task is required to render the policy file {args.policy}")
        task = load_task(args.task, task_settings(args.task_overrides))
        policy, source = load_policy_file(args.policy, task), {"policy": args.policy}
    elif args.policy.isdigit():
        if args.task_overrides:
            raise CommandError("--task-set is for a policy file; a run renders in its own "
                               "task settings")
        task, policy, source = _run_policy(args)
    else:
        raise CommandError(f"policy {args.policy!r}: no such file, and not a run id")
    sampler = threaded_sampler(task, args, args.episodes)
    try:
        info = evaluation_video(policy, task, sampler, Path(args.out), args.episodes,
                                seed=args.seed, options=options)
    except (RenderError, VideoError) as exc:
        raise CommandError(f"policy {args.policy}: {exc}") from exc
    finally:
        sampler.close()
    info.update(task=task.name, **source)
    return _report(info, f"{args.episodes} episode(s) of {task.name}, "
                         f"{sum(info['successes'])} successful")
