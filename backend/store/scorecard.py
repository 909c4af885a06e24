"""The reproduction scorecard: one row per thesis figure and table, its claim, what this
database measured for it, and the verdict — computed from the stored experiments, never typed.

The rows and the comparison that decides each verdict are data
(`experiments/scorecard/thesis.json`); this module finds the latest stored experiment of each
row's experiment file (by the file's `name`), reads its runs' metrics and applies the checks:

- metrics per run: `final` (its last evaluation, mean action), `mean_success` (its success
  averaged over its iterations: the area under its learning curve, i.e. learning speed),
  `fixed_reward` (Table 5.1's figure, backend/core/figures.py);
- `A > B` reproduces when median(A) − median(B) > margin, does not when it is < −margin, and
  is inconclusive in between; `A ~ B` reproduces when |median(A) − median(B)| ≤ margin;
- a check whose variants have no finished run is `incomplete`; a row with no stored
  experiment is `not run`; a row measured elsewhere (a benchmark) says where.

Re-running an experiment and running the command again updates the row. Must not import
FastAPI, torch or the learning code.
"""

from __future__ import annotations

import statistics
from pathlib import Path
from typing import Any

from backend.core.figures import fixed_reward_figure
from backend.core.strict_json import strict_loads

METRICS = ("final", "mean_success", "fixed_reward")
OPERATORS = (">", "~")
VERDICTS = ("reproduces", "does not reproduce", "inconclusive", "incomplete", "not run",
            "measured elsewhere")


class ScorecardError(ValueError):
    """A scorecard file that cannot be used (names the row and field)."""


def load_rows(path: str | Path) -> dict[str, Any]:
    """The scorecard file, checked: every row has a figure and a claim, and either
    `measured_by` or an `experiment` with `checks` whose fields are known."""
    try:
        spec = strict_loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ScorecardError(f"cannot read the scorecard {path}: {exc}") from exc
    rows = spec.get("rows") if isinstance(spec, dict) else None
    if not isinstance(rows, list) or not rows:
        raise ScorecardError(f"{path}: expected an object with a non-empty list `rows`")
    for i, row in enumerate(rows):
        where = f"{path}: rows[{i}]"
        if not isinstance(row, dict) or not row.get("figure") or not row.get("claim"):
            raise ScorecardError(f"{where}: needs `figure` and `claim`")
        if "measured_by" in row:
            continue
        if not row.get("experiment") or not isinstance(row.get("checks"), list) or not row["checks"]:
            raise ScorecardError(f"{where} ({row['figure']}): needs `experiment` and `checks` "
                                 "(or `measured_by`)")
        for j, check in enumerate(row["checks"]):
            if check.get("metric") not in METRICS:
                raise ScorecardError(f"{where}.checks[{j}]: metric {check.get('metric')!r} is "
                                     f"not one of {', '.join(METRICS)}")
            if check.get("op") not in OPERATORS:
                raise ScorecardError(f"{where}.checks[{j}]: op {check.get('op')!r} is not one "
                                     f"of {', '.join(OPERATORS)}")
            if not check.get("a") or not check.get("b"):
                raise ScorecardError(f"{where}.checks[{j}]: needs variants `a` and `b`")
    return spec


def run_values(store: Any, experiment_id: int, metric: str) -> dict[tuple[str, str], list[float]]:
    """(variant, task) → the metric of each finished run of the experiment."""
    values: dict[tuple[str, str], list[float]] = {}
    for run in store.runs.list(experiment_id=experiment_id, descending=False):
        if run.status != "succeeded" or run.variant is None:
            continue
        rows = store.runs.metrics(run.id)
        successes = [r["success_rate"] for r in rows if r.get("success_rate") is not None]
        if metric == "final":
            value = successes[-1] if successes else None
        elif metric == "mean_success":
            value = sum(successes) / len(successes) if successes else None
        else:
            value = fixed_reward_figure(rows)
        if value is not None:
            values.setdefault((run.variant, run.task), []).append(float(value))
    return values


def _summary(values: list[float]) -> dict[str, Any]:
    return {"n": len(values), "median": statistics.median(values), "min": min(values),
            "max": max(values)}


def judge(check: dict[str, Any], a: list[float], b: list[float]) -> dict[str, Any]:
    """One check's verdict from the two variants' per-run values."""
    out: dict[str, Any] = {**check, "a_values": a, "b_values": b}
    if not a or not b:
        return {**out, "verdict": "incomplete"}
    sa, sb = _summary(a), _summary(b)
    diff = sa["median"] - sb["median"]
    margin = float(check.get("margin", 0.0))
    if check["op"] == ">":
        verdict = ("reproduces" if diff > margin else "does not reproduce" if diff < -margin
                   else "inconclusive")
    else:
        verdict = "reproduces" if abs(diff) <= margin else "does not reproduce"
    return {**out, "a_summary": sa, "b_summary": sb, "difference": diff, "verdict": verdict}


def _row_verdict(checks: list[dict[str, Any]]) -> str:
    verdicts = [c["verdict"] for c in checks]
    for verdict in ("does not reproduce", "incomplete", "inconclusive"):
        if verdict in verdicts:
            return verdict
    return "reproduces"


def scorecard(store: Any, spec: dict[str, Any], experiments_folder: Path) -> list[dict[str, Any]]:
    """The scorecard's rows with their measurements and verdicts (see the module docstring)."""
    out = []
    for row in spec["rows"]:
        if "measured_by" in row:
            out.append({**row, "verdict": "measured elsewhere", "checks": []})
            continue
        file = experiments_folder / row["experiment"]
        try:
            name = strict_loads(file.read_text(encoding="utf-8"))["name"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ScorecardError(f"{row['figure']}: experiment file {file} has no name ({exc})") from exc
        found = store.experiments.find(name)
        if not found:
            out.append({**row, "verdict": "not run", "experiment_name": name, "checks": []})
            continue
        experiment = found[-1]
        tasks = experiment.spec.get("tasks", [])
        checks = []
        cache: dict[str, dict[tuple[str, str], list[float]]] = {}
        for check in row["checks"]:
            values = cache.setdefault(check["metric"],
                                      run_values(store, experiment.id, check["metric"]))
            task = check.get("task") or (tasks[0] if tasks else "")
            checks.append(judge({**check, "task": task}, values.get((check["a"], task), []),
                                values.get((check["b"], task), [])))
        out.append({**row, "experiment_name": name, "experiment_id": experiment.id,
                    "experiment_created_at": experiment.created_at, "checks": checks,
                    "verdict": _row_verdict(checks)})
    return out


def _fmt(summary: dict[str, Any] | None, metric: str) -> str:
    if not summary:
        return "no finished run"
    if metric == "fixed_reward":
        return (f"{summary['median']:.0f} [{summary['min']:.0f}–{summary['max']:.0f}], "
                f"n={summary['n']}")
    return (f"{summary['median']:.0%} [{summary['min']:.0%}–{summary['max']:.0%}], "
            f"n={summary['n']}")


def markdown(rows: list[dict[str, Any]], *, title: str, database: str,
             commit: str | None, made_at: str) -> str:
    """The scorecard as a Markdown page (the docs' results/scorecard.md)."""
    lines = [f"# {title}", "",
             f"Generated by `dexstudio experiments scorecard` from `{database}` at {made_at}"
             f" (commit {commit or 'unknown'}); do not edit by hand: re-run the experiments "
             "and the command. Values: median [min–max] over a variant's finished runs; "
             "success metrics are mean-action evaluations (`final`: the last one, "
             "`mean_success`: averaged over the run's iterations).", "",
             "| figure | thesis's claim | measured here | verdict |", "|---|---|---|---|"]
    for row in rows:
        if row["verdict"] == "measured elsewhere":
            measured = row["measured_by"]
        elif row["verdict"] == "not run":
            measured = f"`experiments/{row['experiment']}` not run in this database"
        else:
            parts = []
            for c in row["checks"]:
                parts.append(f"{c['a']} {c['op']} {c['b']} ({c['metric']}, {c['task']}, margin "
                             f"{c.get('margin', 0)}): {_fmt(c.get('a_summary'), c['metric'])} "
                             f"vs {_fmt(c.get('b_summary'), c['metric'])} → {c['verdict']}")
            measured = (f"experiment {row['experiment_id']} (`experiments/{row['experiment']}`): "
                        + "; ".join(parts))
        lines.append(f"| {row['figure']} | {row['claim']} | {measured} | **{row['verdict']}** |")
    return "\n".join(lines) + "\n"
