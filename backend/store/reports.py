"""The report of an experiment, computed from its runs' stored metrics: per variant and task
the learning curve as mean ± std over its runs (one per seed; a fixed-reward variant's
every source run × policy seed) per iteration, the final success (mean ± std, n),
iterations to 80 % and 90 % success (the median over the runs that have ended, a run that
never got there counting as later than any that did, and the range over those that did), training
wall-clock, for fixed-reward variants (and controls that ask for it) the thesis's Table 5.1
figure, the configuration differences between variants, which runs' reward maps can be
shown side by side at one iteration, and how far the sweep is with its time left at its
recent pace.

Everything is recomputed on each request from what is in the database, so a report of a
sweep still running fills in as its runs progress. Must not import FastAPI, torch or the
learning code.
"""

from __future__ import annotations

import itertools
import math
import statistics
import time
from collections.abc import Sequence
from typing import Any

from backend.core.csv_table import csv_text
from backend.core.figures import best_mean_return, fixed_reward_figure
from backend.store.runs import TERMINAL, RunRecord

THRESHOLDS = (0.8, 0.9)
#: Columns of the report table, in order (the CSV header).
TABLE_COLUMNS = (
    "variant", "task", "kind", "algo", "preset", "runs", "succeeded", "running", "queued",
    "failed", "cancelled", "final_success_mean", "final_success_std", "final_success_n",
    "iters_to_80_median", "iters_to_80_min", "iters_to_80_max", "reached_80",
    "iters_to_90_median", "iters_to_90_min", "iters_to_90_max", "reached_90",
    "wall_clock_s_mean", "wall_clock_s_max", "fixed_reward_return_mean",
    "fixed_reward_return_std", "fixed_reward_n", "thesis_value", "reward_of_variant",
    "fixed_reward_best_mean_return_mean", "fixed_reward_best_mean_return_std")
#: How far back a sweep's pace is measured for its time-left estimate; a gap with no
#: iteration written by any of its runs longer than STALL_GAP_S (or 5 of its typical gaps)
#: is a stall — no worker served it — and the pace is taken after it. A pace needs
#: PACE_MIN_SPAN_S of iterations (two runs finishing a second apart would read thousands
#: per hour).
PACE_WINDOW_S = 1800.0
STALL_GAP_S = 600.0
PACE_MIN_SPAN_S = 60.0
#: Algorithms whose runs write reward maps (on relocate): the learned state reward g.
REWARD_MAP_ALGOS = frozenset({"airl"})


def mean_std(values: Sequence[float]) -> tuple[float | None, float | None]:
    """Mean and population standard deviation (the compare page's convention); Nones if empty."""
    if not values:
        return None, None
    mean = sum(values) / len(values)
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))


def first_iteration_reaching(rows: Sequence[dict[str, Any]], threshold: float,
                             key: str = "success_rate") -> int | None:
    """The first iteration whose `key` is at least `threshold` (None: never)."""
    for row in rows:
        value = row.get(key)
        if value is not None and value >= threshold:
            return int(row["iteration"])
    return None


def curve(per_run: Sequence[Sequence[dict[str, Any]]], keys: Sequence[str]) -> dict[str, list]:
    """Per iteration, over the runs that reached it: mean and std of each key, and n."""
    by_iteration: dict[int, list[dict[str, Any]]] = {}
    for rows in per_run:
        for row in rows:
            by_iteration.setdefault(int(row["iteration"]), []).append(row)
    out: dict[str, list] = {"iteration": sorted(by_iteration), "n": []}
    for key in keys:
        out[f"{key}_mean"], out[f"{key}_std"] = [], []
    for iteration in out["iteration"]:
        rows = by_iteration[iteration]
        out["n"].append(len(rows))
        for key in keys:
            mean, std = mean_std([r[key] for r in rows if r.get(key) is not None])
            out[f"{key}_mean"].append(mean)
            out[f"{key}_std"].append(std)
    return out


def median_iterations(reached: Sequence[int], n_runs: int) -> float | None:
    """The median over `n_runs` runs of the iteration each first reached a threshold, of
    which `reached` are the ones that did: a run that did not (yet) counts as later than any
    that did, so the median is None unless more than half of the runs got there. The median
    of the lucky runs alone would read "median 34" where 2 runs of 8 reached it."""
    if n_runs < len(reached):
        raise ValueError(f"{len(reached)} runs reached the threshold out of {n_runs}")
    if n_runs == 0:
        return None
    median = statistics.median(sorted(reached) + [math.inf] * (n_runs - len(reached)))
    return None if math.isinf(median) else float(median)


def sweep_pace(times: Sequence[float], now: float) -> tuple[float | None, bool]:
    """(iterations per hour, stalled) of a sweep from the times its iterations were written:
    the pace over the newest stretch without a stall (None if stalled now or the stretch is
    too short); stalled when nothing was written for longer than a stall's gap."""
    times = sorted(times)
    if not times:
        return None, True
    gaps = [b - a for a, b in itertools.pairwise(times)]
    stall = max(STALL_GAP_S, 5 * statistics.median(gaps)) if gaps else STALL_GAP_S
    if now - times[-1] > stall:
        return None, True
    first = len(times) - 1
    while first > 0 and gaps[first - 1] <= stall:
        first -= 1
    span = times[-1] - times[first]
    return (3600.0 * (len(times) - 1 - first) / span if span >= PACE_MIN_SPAN_S else None), False


def sweep_progress(runs: Sequence[RunRecord], recent: Sequence[float], now: float,
                   window_s: float = PACE_WINDOW_S) -> dict[str, Any]:
    """How far a sweep is and how long the rest takes at its recent pace (`sweep_pace` of
    the times in `recent` its iterations were written, within `window_s` of `now`). A failed
    or cancelled run's iterations still to come count as none, and a running run whose
    worker's lease ran out counts from its checkpoint (the rest is redone when it is
    reclaimed); `eta_s` is None while iterations remain and no pace is known; `stalled`:
    iterations remain, no running run holds a live lease and none was written for longer
    than a stall's gap (no worker serves the sweep; a first iteration still under way on a
    live worker is not a stall)."""
    done = total = 0
    live = False
    for run in runs:
        if run.status == "succeeded":
            ran = run.iterations
        elif run.status == "running" and (run.lease_expires_at or 0.0) <= now:
            ran = max(run.checkpoint_iteration, 0)
        else:
            ran = max(run.iteration, 0)
            live = live or run.status == "running"
        done += ran
        total += ran if run.status in ("failed", "cancelled") else run.iterations
    times = [t for t in recent if now - window_s <= t <= now]
    per_hour, quiet = sweep_pace(times, now)
    remaining = total - done
    eta = 0.0 if remaining <= 0 else (3600.0 * remaining / per_hour if per_hour else None)
    return {"iterations_done": done, "iterations_total": total, "window_s": window_s,
            "iterations_in_window": len(times), "iterations_per_hour": per_hour, "eta_s": eta,
            "stalled": quiet and not live and remaining > 0,
            "last_iteration_at": max(times, default=None)}


def _flat_config(run: RunRecord, variant: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"algo": run.algo, "preset": run.preset}
    out.update({f"task.{k}": v for k, v in run.task_overrides.items()})
    out.update({k: v for k, v in run.config.items() if k != "seed"})
    # What a fixed-reward variant trains on is its difference from the others: the source
    # variant and the checkpoint asked for (None: the source's last), from the spec, which
    # says it before the run starts and after.
    if variant.get("fixed_reward_of"):
        out["reward_of.variant"] = variant["fixed_reward_of"]
        out["reward_of.iteration"] = variant.get("reward_iteration")
    return out


def _group_row(variant: dict[str, Any], task: str, runs: list[RunRecord],
               metrics: dict[int, list[dict[str, Any]]]) -> dict[str, Any]:
    statuses = [r.status for r in runs]
    finished = [r for r in runs if r.status == "succeeded"]
    finals = [metrics[r.id][-1] for r in finished if metrics[r.id]]
    success_mean, success_std = mean_std([m["success_rate"] for m in finals
                                          if m.get("success_rate") is not None])
    row: dict[str, Any] = {
        "variant": variant["name"], "task": task,
        "kind": "fixed_reward" if variant.get("fixed_reward_of") else "train",
        "algo": runs[0].algo, "preset": runs[0].preset, "runs": len(runs),
        **{s: statuses.count(s) for s in ("succeeded", "running", "queued", "failed",
                                          "cancelled")},
        "final_success_mean": success_mean, "final_success_std": success_std,
        "final_success_n": len([m for m in finals if m.get("success_rate") is not None]),
    }
    # Iterations to a threshold are counted over the runs that have ended: a run still under
    # way that has not got there yet is undecided, and counting it as "never" read "3/7" and
    # no median where six runs had ended and the seventh was at its 12th iteration.
    with_metrics = [metrics[r.id] for r in runs if metrics[r.id] and r.status in TERMINAL]
    for threshold in THRESHOLDS:
        label = round(threshold * 100)
        reached = [it for rows in with_metrics
                   if (it := first_iteration_reaching(rows, threshold)) is not None]
        row.update({f"iters_to_{label}_median": median_iterations(reached, len(with_metrics)),
                    f"iters_to_{label}_min": min(reached, default=None),
                    f"iters_to_{label}_max": max(reached, default=None),
                    f"reached_{label}": f"{len(reached)}/{len(with_metrics)}"})
    walls = [m["wall_time_s"] for m in finals if m.get("wall_time_s") is not None]
    row["wall_clock_s_mean"], _ = mean_std(walls)
    row["wall_clock_s_max"] = max(walls) if walls else None
    # Fixed-reward variants, and controls that ask for it (`return_figures`).
    fixed = row["kind"] == "fixed_reward" or bool(variant.get("return_figures"))
    figure_of = {r.id: f for r in finished if (f := fixed_reward_figure(metrics[r.id])) is not None}
    figures = list(figure_of.values())
    best_means = [f for r in finished if (f := best_mean_return(metrics[r.id])) is not None]
    figure_mean, figure_std = mean_std(figures) if fixed else (None, None)
    best_mean, best_std = mean_std(best_means) if fixed else (None, None)
    # Per learned reward (source run): with several policy seeds on each, how far the rewards
    # differ from each other beside how much the fresh policy's luck moves one reward's figure.
    by_source: dict[int, list[float]] = {}
    for r in finished:
        if r.id in figure_of and (r.reward_of or {}).get("run_id") is not None:
            by_source.setdefault(int(r.reward_of["run_id"]), []).append(figure_of[r.id])
    row["fixed_reward_by_source"] = [
        dict(zip(("run_id", "n", "mean", "std"), (run_id, len(values), *mean_std(values)),
                 strict=True))
        for run_id, values in sorted(by_source.items())
    ] if row["kind"] == "fixed_reward" else None
    row.update(fixed_reward_return_mean=figure_mean, fixed_reward_return_std=figure_std,
               fixed_reward_n=len(figures) if fixed else None,
               thesis_value=(variant.get("thesis") or {}).get(task),
               fixed_reward_best_mean_return_mean=best_mean,
               fixed_reward_best_mean_return_std=best_std,
               reward_of_variant=variant.get("fixed_reward_of"))
    return row


def experiment_report(store: Any, experiment_id: int) -> dict[str, Any]:
    """The report of one experiment (see the module docstring); `store` is a `Store`."""
    experiment = store.experiments.get(experiment_id)
    runs = store.runs.list(experiment_id=experiment_id, descending=False)
    metrics = {r.id: store.runs.metrics(r.id) for r in runs}
    variants = experiment.spec.get("variants", [])
    tasks = experiment.spec.get("tasks", [])
    groups: list[dict[str, Any]] = []
    table: list[dict[str, Any]] = []
    for variant in variants:
        for task in tasks:
            members = sorted((r for r in runs if r.variant == variant["name"] and r.task == task),
                             key=lambda r: (r.seed, r.id))
            if not members:
                continue
            row = _group_row(variant, task, members, metrics)
            table.append(row)
            groups.append({
                "variant": variant["name"], "task": task, "kind": row["kind"],
                "algo": members[0].algo, "preset": members[0].preset,
                "group_id": members[0].group_id,
                "runs": [{"id": r.id, "seed": r.seed, "status": r.status,
                          "iteration": r.iteration, "iterations": r.iterations,
                          "last_success": r.last_success, "reward_of": r.reward_of}
                         for r in members],
                "curves": curve([metrics[r.id] for r in members],
                                ("success_rate", "return_mean")),
                "config": _flat_config(members[0], variant),
            })
    now = time.time()
    progress = sweep_progress(runs, store.runs.metric_times([r.id for r in runs],
                                                            now - PACE_WINDOW_S), now)
    return {"experiment": experiment.to_dict(), "progress": progress,
            "groups": groups, "table": table,
            "columns": list(TABLE_COLUMNS), "config_differences": _differences(groups),
            "reward_maps": _reward_maps(store, groups)}


def _differences(groups: list[dict[str, Any]]) -> dict[str, Any]:
    """The settings whose values differ between the variants (first run of each group)."""
    configs = [g["config"] for g in groups]
    keys = sorted({k for c in configs for k in c})
    differing = [k for k in keys if len({repr(c.get(k)) for c in configs}) > 1]
    return {"keys": differing,
            "rows": [{"variant": g["variant"], "task": g["task"],
                      "values": {k: g["config"].get(k) for k in differing}} for g in groups]}


def _reward_maps(store: Any, groups: list[dict[str, Any]]) -> dict[str, Any] | None:
    """One run per AIRL variant (the one with the latest reward map, the lowest seed among
    equals: a seed that failed early does not hold the comparison back) and the latest
    iteration at which all of them have a reward map, so the maps compare the variants at
    equal training."""
    chosen = []
    for group in groups:
        if group["algo"] not in REWARD_MAP_ALGOS or group["kind"] != "train":
            continue
        candidates = [(iterations, run["id"]) for run in group["runs"]
                      if (iterations := store.runs.artifact_iterations(run["id"], "reward_map"))]
        if candidates:
            # max() keeps the first of equals, and the runs are in seed order.
            iterations, run_id = max(candidates, key=lambda c: c[0][-1])
            chosen.append({"variant": group["variant"], "task": group["task"],
                           "run_id": run_id, "iterations": iterations})
    if not chosen:
        return None
    common = set(chosen[0]["iterations"]).intersection(*(c["iterations"] for c in chosen[1:]))
    return {"iteration": max(common) if common else None,
            "runs": [{k: c[k] for k in ("variant", "task", "run_id")} | {
                "iteration": max(common) if common else c["iterations"][-1]} for c in chosen]}


def table_csv(table: Sequence[dict[str, Any]]) -> str:
    """The report table as CSV (TABLE_COLUMNS; empty cells for None; formula-safe text)."""
    return csv_text(TABLE_COLUMNS, table)
