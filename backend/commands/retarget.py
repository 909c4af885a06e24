"""`dexstudio demonstrate` and `dexstudio retarget`: keypoints → retargeter → stored demos.

* `demonstrate` records episodes of the synthetic demonstrator (backend.retarget.synthetic)
  through the full retargeting path (validation, calibration, base alignment, IK, control
  mode, optional PSO) into the store, as the studio would for a person.
* `retarget FILE` retargets a keypoint recording (JSON lines or NPZ, see
  backend.retarget.sources) offline, with or without PSO, into one stored demo.

The last stdout line of each is one JSON object. This is the only retargeting module that
touches the store.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from backend.commands import CommandError, progress_bar, say, settings_from
from backend.sim.constants import CONTROL_MODES

if TYPE_CHECKING:  # the retargeter (MuJoCo) is imported only when a command runs
    from backend.retarget.synthetic import DemonstratorConfig

log = logging.getLogger(__name__)


def _on_off(value: str) -> bool:
    if value.lower() in ("on", "true", "yes", "1"):
        return True
    if value.lower() in ("off", "false", "no", "0"):
        return False
    raise argparse.ArgumentTypeError(f"expected on or off, got {value!r}")


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser(
        "demonstrate", parents=[common],
        help="record synthetic-demonstrator episodes through the retargeter into the store")
    p.add_argument("--task", default="relocate", help="task: relocate, door, hammer or pen (the "
                   "tasks with a synthetic demonstrator, backend.retarget.task_registry)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--pso", type=_on_off, default=True, metavar="on|off")
    p.add_argument("--pso-set", dest="pso_overrides", action="append", default=[],
                   metavar="KEY=VALUE",
                   help="swarm setting (repeatable), a PSOConfig field, e.g. --pso-set "
                        "pipeline_lag_steps=2 (stored with each demo's pso_settings)")
    p.add_argument("--control", choices=CONTROL_MODES, default="position")
    p.add_argument("--noise-mm", type=float, default=None,
                   help="tracking noise std per coordinate, mm (default: SyntheticConfig's)")
    p.add_argument("--synthetic", dest="synthetic_overrides", action="append", default=[],
                   metavar="KEY=VALUE",
                   help="synthetic-demonstrator setting override (repeatable), e.g. "
                        "--synthetic carry_s=0.35 (relocate: SyntheticConfig in "
                        "backend/retarget/synthetic.py; door, hammer, pen: DoorSyntheticConfig "
                        "etc. in backend/retarget/synthetic_<task>.py; docs/demonstrating.md)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--target-rate-cutoff-hz", type=float, default=None, metavar="HZ",
                   help="low-pass of the retargeted joint-target rates in the servo command "
                        "(default 0: raw frame differences; e.g. 3 for smoother, but for DAPG "
                        "slower-to-learn, labels)")
    p.add_argument("--demonstrator", default=None,
                   help="name stored with the demos and its calibration (default synthetic-SEED)")
    p.add_argument("--steps", type=int, default=None, help="steps per episode (default: horizon)")
    p.add_argument("--tag", action="append", default=[], help="tag to add (repeatable)")
    p.add_argument("--keypoints-out", type=Path, default=None, metavar="DIR",
                   help="also write each episode's tracker frames (with its init_state) to "
                        "DIR/<task>-<demonstrator>-<episode>.jsonl, a recording `dexstudio "
                        "retarget` reads back")
    p.set_defaults(func=cmd_demonstrate)

    p = subparsers.add_parser("retarget", parents=[common],
                              help="retarget a keypoint recording (.jsonl/.npz) into a demo")
    p.add_argument("file", type=Path)
    p.add_argument("--task", default="relocate",
                   help="task the recording demonstrates: relocate, door, hammer or pen")
    p.add_argument("--pso", type=_on_off, default=False, metavar="on|off")
    p.add_argument("--control", choices=CONTROL_MODES, default="position")
    p.add_argument("--demonstrator", default="unknown",
                   help="whose recording (uses that demonstrator's stored calibration)")
    p.add_argument("--seed", type=int, default=0,
                   help="scene layout seed, when the recording does not carry its init_state")
    p.add_argument("--rate-hz", type=float, default=100.0,
                   help="frame rate of an NPZ recording without timestamps")
    p.add_argument("--tag", action="append", default=[], help="tag to add (repeatable)")
    p.set_defaults(func=cmd_retarget)


def _jsonable(value: Any) -> Any:
    """Dataclass dicts with numpy scalars/arrays and tuples → plain JSON values."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def synthetic_overrides(pairs: list[str], config_class: type[DemonstratorConfig] | None = None
                        ) -> dict[str, Any]:
    """`--synthetic KEY=VALUE` strings → field overrides of a synthetic demonstrator's settings
    (`config_class`, a DemonstratorConfig; default relocate's SyntheticConfig), read by each
    field's type and checked against its range now rather than at the first episode. A
    ConfigError (a ValueError) names the pair, the setting and the bad value."""
    from backend.core.settings_model import ConfigError
    from backend.retarget.synthetic import SyntheticConfig

    cls = config_class or SyntheticConfig
    out: dict[str, Any] = {}
    for pair in pairs:  # one at a time, so that the error names the pair at fault
        try:
            out.update(cls.parse_overrides([pair]))
            cls(**out)
        except ConfigError as exc:
            raise ConfigError(f"--synthetic {pair!r}: {exc.message}", exc.field) from exc
    return out


def _open_store(args: argparse.Namespace):
    from backend.store import Store

    settings = settings_from(args)
    settings.db.parent.mkdir(parents=True, exist_ok=True)
    return Store.open(settings.db)


def _load_task(name: str, control: str):
    """The task's MDP of the recording's control mode (velocity control: velocity servos,
    the hand's joint velocities in the observation)."""
    from backend.sim.tasks import load

    try:
        return load(name, control=control)
    except KeyError as exc:
        raise CommandError(str(exc.args[0])) from exc


def cmd_demonstrate(args: argparse.Namespace) -> int:
    from backend.core.settings_model import ConfigError
    from backend.retarget.calibration import HandCalibration, calibrate
    from backend.retarget.pso import PSOConfig
    from backend.retarget.retargeter import OnlineRetargeter, RetargetConfig, run_episode
    from backend.retarget.sources import write_jsonl
    from backend.retarget.task_registry import retarget_task
    from backend.sim.env import Simulation
    from backend.sim.rollout import initial_state
    from backend.store import DemoMeta

    if args.episodes < 1:
        raise CommandError(f"--episodes must be at least 1, got {args.episodes}")
    task = _load_task(args.task, args.control)
    try:
        entry = retarget_task(task.name)
    except KeyError as exc:
        raise CommandError(str(exc.args[0])) from exc
    overrides: dict[str, Any] = {} if args.noise_mm is None else {"noise_mm": args.noise_mm}
    try:
        overrides.update(synthetic_overrides(args.synthetic_overrides, entry.synthetic_config))
        synthetic = entry.synthetic_config(**overrides)
    except ValueError as exc:
        raise CommandError(str(exc)) from exc
    # Every setting checked before anything is stored (the calibration below).
    cutoff = {} if args.target_rate_cutoff_hz is None else {
        "target_rate_cutoff_hz": args.target_rate_cutoff_hz}
    try:
        pso = PSOConfig(**{"seed": args.seed,
                           **PSOConfig.parse_overrides(args.pso_overrides)})
        config = RetargetConfig(control=args.control, pso_enabled=args.pso, pso=pso, **cutoff)
    except ConfigError as exc:
        raise CommandError(f"--pso-set: {exc}" if args.pso_overrides else str(exc)) from exc
    name = args.demonstrator or f"synthetic-{args.seed}"
    steps = args.steps or task.config.horizon
    if args.keypoints_out is not None:
        try:
            args.keypoints_out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CommandError(f"--keypoints-out {args.keypoints_out}: {exc}") from exc
    demonstrator = entry.demonstrator(task, config=synthetic, seed=args.seed)
    store = _open_store(args)
    stored = store.demonstrators.get_calibration(name)
    if stored is not None:
        calibration = HandCalibration.from_dict(stored)
    else:
        from backend.retarget.ik import HandKinematics

        calibration = calibrate(demonstrator.neutral_capture(seed=args.seed),
                                HandKinematics(task).rest)
        store.demonstrators.set_calibration(name, calibration.to_dict())
        print(f"calibrated {name}: scale {calibration.scale:.3f}")
    sim = Simulation(task)
    retargeter = OnlineRetargeter(task, sim, config=config, calibration=calibration,
                                  workspace=demonstrator.workspace)
    successes, ids, step_ms, pso_ms = 0, [], [], []
    started = time.perf_counter()
    bar = progress_bar(args.episodes, f"demonstrate {task.name}", "episode")
    try:
        for episode in range(args.episodes):
            state = initial_state(task, args.seed, episode)
            frames = demonstrator.episode(state, steps=steps, seed=args.seed * 100_003 + episode)
            if args.keypoints_out is not None:
                write_jsonl(args.keypoints_out / f"{task.name}-{name}-{episode}.jsonl", frames,
                            init_state=state)
            traj, stats = run_episode(retargeter, frames, state)
            successes += int(stats.success)
            step_ms.append(stats.mean_step_ms)
            if stats.pso_steps:
                pso_ms.append(stats.mean_pso_step_ms)
            meta = DemoMeta(
                task=task.name, demonstrator=name, source="synthetic",
                control_mode=args.control, pso_enabled=args.pso,
                pso_settings=pso.to_dict() if args.pso else {},
                tags=["synthetic", *args.tag], success=stats.success,
                extra=_jsonable({"synthetic": synthetic.to_dict(), "stats": asdict(stats),
                                 "retarget": {"control": retargeter.control.to_dict(),
                                              "target_rate_cutoff_hz":
                                                  config.target_rate_cutoff_hz,
                                              "calibration": calibration.to_dict(),
                                              "workspace": retargeter.workspace.to_dict()},
                                 "seed": args.seed, "episode": episode}))
            demo_id = store.demos.add(traj, meta)
            ids.append(demo_id)
            say(f"episode {episode}: demo {demo_id} {'success' if stats.success else 'failure'}"
                f" ({traj.success_steps} goal steps, {stats.pso_steps} PSO steps, "
                f"{stats.control_hz:.0f} Hz)")
            bar.update(1)
            bar.set_postfix_str(f"{successes} successful")
    finally:
        bar.close()
        retargeter.close()
    control_hz = 1e3 / float(np.mean(step_ms))
    summary = {"episodes": args.episodes, "successes": successes, "pso": args.pso,
               "control": args.control, "control_hz": round(control_hz, 1),
               "pso_hz": round(1e3 / float(np.mean(pso_ms)), 1) if pso_ms else None,
               "demonstrator": name, "ids": ids,
               "wall_s": round(time.perf_counter() - started, 1)}
    print(json.dumps(summary))
    return 0


def cmd_retarget(args: argparse.Namespace) -> int:
    from backend.core.settings_model import ConfigError
    from backend.retarget.calibration import HandCalibration
    from backend.retarget.keypoints import KeypointError
    from backend.retarget.pso import PSOConfig
    from backend.retarget.retargeter import RetargetConfig, retarget_frames
    from backend.retarget.sources import RecordingSource
    from backend.retarget.task_registry import retarget_task
    from backend.sim.rollout import initial_state
    from backend.sim.tasks import StateError
    from backend.store import DemoMeta

    if not args.file.is_file():
        raise CommandError(f"no such file: {args.file}")
    task = _load_task(args.task, args.control)
    try:
        retarget_task(task.name)
    except KeyError as exc:
        raise CommandError(str(exc.args[0])) from exc
    try:
        recording = RecordingSource(args.file, rate_hz=args.rate_hz)
    except (KeypointError, OSError, ValueError) as exc:
        raise CommandError(f"cannot read the recording: {exc}") from exc
    if recording.init_state is not None:
        state = recording.init_state
    else:
        state = initial_state(task, args.seed)
        log.info("%s carries no init_state; scene sampled with seed %d", args.file, args.seed)
    store = _open_store(args)
    stored = store.demonstrators.get_calibration(args.demonstrator)
    calibration = HandCalibration.from_dict(stored) if stored else HandCalibration()
    try:
        config = RetargetConfig(control=args.control, pso_enabled=args.pso,
                                pso=PSOConfig(seed=args.seed))
    except ConfigError as exc:
        raise CommandError(str(exc)) from exc
    try:
        traj, stats = retarget_frames(task, recording.frames, state, config=config,
                                      calibration=calibration)
    except (KeypointError, StateError) as exc:
        raise CommandError(f"{args.file}: {exc}") from exc
    meta = DemoMeta(task=task.name, demonstrator=args.demonstrator, source="retarget",
                    control_mode=args.control, pso_enabled=args.pso,
                    pso_settings=config.pso.to_dict() if args.pso else {},
                    tags=list(args.tag), success=stats.success,
                    extra=_jsonable({"file": str(args.file), "stats": asdict(stats),
                                     "calibration": calibration.to_dict()}))
    demo_id = store.demos.add(traj, meta)
    print(f"retargeted {len(recording.frames)} frames of {args.file} into demo {demo_id} "
          f"({traj.length} steps, {'success' if stats.success else 'failure'}, "
          f"{stats.rejected_frames} frames rejected)")
    print(json.dumps({"id": demo_id, "steps": traj.length, "success": stats.success,
                      "pso": args.pso, "pso_steps": stats.pso_steps,
                      "control_hz": round(stats.control_hz, 1)}))
    return 0
