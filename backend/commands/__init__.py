"""CLI sub-commands, one module per area; each exposes `register(subparsers, common)`."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from backend.core.config import Settings
from backend.sim.constants import ENVS_PER_THREAD


class CommandError(Exception):
    """A user-facing error: printed as `error: <message>` with exit status 2."""


def progress_bar(total: int, desc: str, unit: str = "it") -> Any:
    """A tqdm bar on stderr while stderr is a terminal; disabled (nothing drawn) otherwise, so
    logs and pipes get only the commands' plain lines. Print those lines with `say`."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True,
                disable=not sys.stderr.isatty())


def say(line: str) -> None:
    """Print a line on stdout without tearing a progress bar drawn on the terminal."""
    from tqdm import tqdm

    tqdm.write(line, file=sys.stdout)
    sys.stdout.flush()


def fmt_value(value: Any, digits: int = 4) -> str:
    """A metric for a command's plain lines: "-" for none, floats to `digits` significant,
    except that a float too large for that is printed whole: returns such as hammer's 6125.23
    read "6125", not "6.13e+03"."""
    if value is None:
        return "-"
    if isinstance(value, float):
        if 10 ** digits <= abs(value) < 1e12:
            return f"{value:.0f}"
        return f"{value:.{digits}g}"
    return str(value)


#: `--envs` help of every command that samples.
ENVS_HELP = (f"simulations stepped together (default: {ENVS_PER_THREAD} per sampler thread, "
             "DEXSTUDIO_SAMPLER_THREADS, and no more than the episodes sampled at once)")


def add_task_set(parser: argparse.ArgumentParser,
                 help: str = "task setting (repeatable; a run's task_overrides), e.g. "
                             "control=velocity for a velocity-control policy") -> None:
    """`--task-set KEY=VALUE`: the task's MDP settings (TaskConfig fields)."""
    parser.add_argument("--task-set", dest="task_overrides", action="append", default=[],
                        metavar="KEY=VALUE", help=help)


def task_settings(assignments: list[str]) -> dict[str, Any]:
    """`--task-set KEY=VALUE` assignments → task_overrides (typed by TaskConfig)."""
    from backend.core.settings_model import ConfigError
    from backend.sim.tasks import TaskConfig

    try:
        return TaskConfig.parse_overrides(assignments)
    except ConfigError as exc:
        raise CommandError(f"--task-set: {exc}") from exc


def load_task(name: str, overrides: dict[str, Any]) -> Any:
    """The task with task_overrides, or a CommandError naming the bad setting."""
    from backend.sim import tasks

    try:
        return tasks.load(name, **overrides)
    except (ValueError, KeyError) as exc:  # ConfigError is a ValueError
        raise CommandError(f"--task-set: {exc.args[0] if exc.args else exc}") from exc


def settings_from(args: argparse.Namespace, **extra: object) -> Settings:
    """Settings from the environment, overridden by the flags that were given."""
    values = {k: v for k, v in extra.items() if v is not None}
    if getattr(args, "db", None):
        values["db"] = args.db
    return Settings(**values)


def threaded_sampler(task: Any, args: argparse.Namespace, work: int | None) -> Any:
    """The batched sampler a command samples `work` episodes per call with: the settings'
    sampler threads, `--envs` simulations (default: ENVS_PER_THREAD per thread)."""
    from backend.sim.sampler import batch_envs, make_sampler  # MuJoCo: only when sampling

    threads = settings_from(args).sampler_threads
    return make_sampler(task, "threaded", n_envs=batch_envs(threads, args.envs, work),
                        n_threads=threads)


def load_policy_file(path: str, task: Any | None) -> Any:
    """A policy file (.pt from DexStudio, or an mjrl/DAPG pickle), checked against `task`'s
    dimensions when one is given, or a CommandError naming the file and what is wrong."""
    from backend.learn.export import PolicyFileError, load_any_policy
    from backend.learn.mjrl_import import MjrlImportError, UnsafePickleError

    try:
        if task is None:
            return load_any_policy(path)
        return load_any_policy(path, obs_dim=task.obs_dim, act_dim=task.act_dim)
    except (PolicyFileError, MjrlImportError, UnsafePickleError, OSError) as exc:
        raise CommandError(f"cannot load policy {path}: {exc}") from exc


def positive_int(text: str) -> int:
    """argparse type for counts: an integer >= 1 (argparse names the flag in its error)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value
