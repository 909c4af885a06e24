"""The figures of an experiment report, as plotly figures: one definition for the shareable
HTML report (backend/store/report_html.py) and the image files of `dexstudio experiments
report ID --format png|svg` (the docs' results figures are made that way, from stored runs).

Per task: the success-rate and true-return curves (mean ± std over each variant's runs, one
band per variant) and the final success per variant (mean ± std, with every run's own value
as a dot); for experiments with fixed-reward variants, the Table 5.1 figure per variant beside
the thesis's value. Made from `experiment_report`'s dict, so a figure shows the numbers of the
report page, its JSON and CSV. Image files are drawn by Kaleido in a headless Chromium (the
Debian package `make test` installs); `write_images` says so when there is none. Must not import
FastAPI, torch or the learning code.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

PALETTE = ("#0969da", "#cf222e", "#1a7f37", "#8250df", "#bf8700", "#0a3069", "#d1242f")
IMAGE_FORMATS = ("png", "svg")
#: Where Kaleido looks for a browser when BROWSER_PATH is unset (Debian's Chromium first).
BROWSERS = ("/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome")


class FigureError(RuntimeError):
    """Images cannot be drawn here (no browser for Kaleido, an unknown format...)."""


def curve_figure(groups: list[dict[str, Any]], task: str, key: str, title: str,
                 percent: bool) -> Any:
    """One metric's curves on one task: per variant its mean line and a ± std band."""
    import plotly.graph_objects as go

    fig = go.Figure()
    for i, group in enumerate(g for g in groups if g["task"] == task):
        c = group["curves"]
        xs, mean, std = c["iteration"], c[f"{key}_mean"], c[f"{key}_std"]
        if not xs:
            continue
        colour = PALETTE[i % len(PALETTE)]
        upper = [m + s if m is not None and s is not None else None
                 for m, s in zip(mean, std, strict=True)]
        lower = [m - s if m is not None and s is not None else None
                 for m, s in zip(mean, std, strict=True)]
        fig.add_scatter(x=xs, y=upper, mode="lines", line={"width": 0, "color": colour},
                        showlegend=False, hoverinfo="skip")
        fig.add_scatter(x=xs, y=lower, mode="lines", line={"width": 0, "color": colour},
                        fill="tonexty", fillcolor=_translucent(colour, 0.2), showlegend=False,
                        hoverinfo="skip")
        fig.add_scatter(x=xs, y=mean, mode="lines", line={"color": colour, "width": 2},
                        name=f"{group['variant']} (N={max(c['n'], default=0)})",
                        customdata=c["n"],
                        hovertemplate="iteration %{x}: %{y:.3g} (n=%{customdata})<extra></extra>")
    _layout(fig, f"{title} — {task}", "iteration", title)
    if percent:
        fig.update_yaxes(tickformat=".0%", range=[-0.02, 1.02])
    return fig


def final_success_figure(report: dict[str, Any], task: str) -> Any:
    """Final success per variant on one task: a bar at the mean, ± std, each run a dot."""
    import plotly.graph_objects as go

    fig = go.Figure()
    rows = [r for r in report["table"] if r["task"] == task]
    groups = {g["variant"]: g for g in report["groups"] if g["task"] == task}
    names = [r["variant"] for r in rows]
    labels = [f"{r['variant']} (n={r['final_success_n']})" for r in rows]
    fig.add_bar(x=labels, y=[r["final_success_mean"] for r in rows],
                error_y={"type": "data", "array": [r["final_success_std"] or 0 for r in rows]},
                marker_color=[PALETTE[i % len(PALETTE)] for i in range(len(rows))],
                opacity=0.8, name="mean ± std", showlegend=False)
    xs, ys = [], []
    for name, label in zip(names, labels, strict=True):
        for run in groups.get(name, {}).get("runs", []):
            if run["status"] == "succeeded" and run["last_success"] is not None:
                xs.append(label)
                ys.append(run["last_success"])
    fig.add_scatter(x=xs, y=ys, mode="markers", name="one run",
                    marker={"color": "#1f2328", "size": 7, "symbol": "circle-open"})
    _layout(fig, f"final success (last evaluation) — {task}", "variant", "success rate")
    fig.update_yaxes(tickformat=".0%", range=[0, 1.1])
    return fig


def table51_figure(report: dict[str, Any]) -> Any | None:
    """Table 5.1's figure per fixed-reward variant (and controls that report it), with the
    thesis's value as a diamond; None when the experiment has none."""
    import plotly.graph_objects as go

    rows = [r for r in report["table"] if r.get("fixed_reward_return_mean") is not None]
    if not rows:
        return None
    labels = [f"{r['variant']} ({r['task']}, n={r['fixed_reward_n']})" for r in rows]
    fig = go.Figure()
    fig.add_bar(x=labels, y=[r["fixed_reward_return_mean"] for r in rows],
                error_y={"type": "data", "array": [r["fixed_reward_return_std"] or 0 for r in rows]},
                name="measured (mean ± std)", marker_color=PALETTE[0], opacity=0.8)
    thesis = [(label, r["thesis_value"]) for label, r in zip(labels, rows, strict=True)
              if r.get("thesis_value") is not None]
    if thesis:
        fig.add_scatter(x=[t[0] for t in thesis], y=[t[1] for t in thesis], mode="markers",
                        name="thesis", marker={"symbol": "diamond", "size": 11,
                                               "color": PALETTE[1]})
    _layout(fig, "Table 5.1: mean over iterations of the batch's best true return",
            "variant", "true return")
    return fig


def report_figures(report: dict[str, Any]) -> list[tuple[str, Any]]:
    """(file stem, figure) of every figure of the report, in reading order."""
    figures: list[tuple[str, Any]] = []
    for task in dict.fromkeys(g["task"] for g in report["groups"]):
        figures.append((f"{task}-success", curve_figure(
            report["groups"], task, "success_rate", "success rate (mean action)", True)))
        figures.append((f"{task}-return", curve_figure(
            report["groups"], task, "return_mean", "true return (training episodes)", False)))
        figures.append((f"{task}-final", final_success_figure(report, task)))
    table = table51_figure(report)
    if table is not None:
        figures.append(("table-5.1", table))
    return figures


def _translucent(colour: str, alpha: float) -> str:
    """A #rrggbb colour as rgba with `alpha` (a band under its line, in images too)."""
    r, g, b = (int(colour[i:i + 2], 16) for i in (1, 3, 5))
    return f"rgba({r}, {g}, {b}, {alpha})"


def _layout(fig: Any, title: str, x: str, y: str) -> None:
    fig.update_layout(title=title, template="plotly_white", height=380,
                      margin={"l": 60, "r": 20, "t": 50, "b": 45},
                      xaxis_title=x, yaxis_title=y, legend={"orientation": "h", "y": -0.25})


def browser() -> str:
    """The browser Kaleido draws with: $BROWSER_PATH, else the first of BROWSERS found."""
    path = os.environ.get("BROWSER_PATH") or next(
        (b for b in BROWSERS if Path(b).is_file()), None) or shutil.which("chromium")
    if not path:
        raise FigureError("PNG and SVG figures are drawn by Kaleido in a headless Chromium, and "
                          "none was found: install it (apt-get install chromium; `make test` "
                          "does) or set BROWSER_PATH to a Chrome/Chromium executable")
    return path


def shown_path(path: str | Path) -> str:
    """A path as generated files record it: relative to the working folder when inside it,
    else the file name alone (no machine's absolute paths in a committed figure or page)."""
    path = Path(path)
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return path.name


def source_commit(ignore: str | Path | None = None) -> str | None:
    """The git commit of the code making the figures, when it runs from a checkout; with
    "+changes" when tracked files differ from it, those under `ignore` (the folder being
    regenerated) apart."""
    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return None
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"],
                             capture_output=True, text=True, timeout=10, check=True).stdout
        spec = [] if ignore is None else [
            "--", ".", f":(exclude){Path(ignore).resolve().relative_to(root)}"]
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                "--untracked-files=no", *spec], capture_output=True, text=True,
                               timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return out.strip() + ("+changes" if dirty else "")


def _commit_ignoring(folder: Path) -> str | None:
    try:
        return source_commit(ignore=folder)
    except ValueError:  # the folder is outside the checkout: nothing to leave out
        return source_commit()


def write_images(report: dict[str, Any], folder: str | Path, fmt: str, *,
                 database: str) -> dict[str, Any]:
    """Draw every figure of the report into a new folder as `<stem>.<fmt>`, with
    `figures.json` saying which experiment, database and commit made them. The folder must
    not exist; a failure leaves none."""
    if fmt not in IMAGE_FORMATS:
        raise FigureError(f"unknown image format {fmt!r}; expected one of {', '.join(IMAGE_FORMATS)}")
    folder = Path(folder)
    if folder.exists():
        raise FigureError(f"{folder} exists; figures go into a new folder (nothing was written)")
    figures = report_figures(report)
    if not figures:
        raise FigureError(f"experiment {report['experiment']['id']} has no runs with metrics "
                          "yet: nothing to draw")
    os.environ.setdefault("BROWSER_PATH", browser())
    import logging

    import plotly.io as pio

    # Kaleido and its browser driver log every temporary folder at INFO: not a user's news.
    for name in ("kaleido", "choreographer", "logistro"):
        logging.getLogger(name).setLevel(logging.WARNING)

    folder.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder.parent, prefix=".dexstudio-figures-") as tmp:
        out = Path(tmp) / "figures"
        out.mkdir()
        paths = [out / f"{stem}.{fmt}" for stem, _ in figures]
        try:
            # One browser for all of them (Kaleido starts one per call otherwise).
            pio.write_images([fig for _, fig in figures], paths, format=fmt, width=900,
                             height=420, scale=2 if fmt == "png" else 1)
        except Exception as exc:  # Kaleido's errors: browser failed to start, timed out...
            raise FigureError(f"Kaleido could not draw the figures: {type(exc).__name__}: "
                              f"{exc}") from exc
        experiment = report["experiment"]
        manifest = {
            "experiment": {"id": experiment["id"], "name": experiment["name"]},
            "database": shown_path(database), "commit": _commit_ignoring(folder),
            "made_at": datetime.now(UTC).isoformat(timespec="seconds"),
            "command": f"dexstudio experiments report {experiment['id']} --format {fmt} "
                       f"-o {shown_path(folder)} --db {shown_path(database)}",
            "figures": [{"file": p.name, "title": fig.layout.title.text}
                        for p, (_, fig) in zip(paths, figures, strict=True)],
        }
        (out / "figures.json").write_text(json.dumps(manifest, indent=2) + "\n")
        os.rename(out, folder)
    return {**manifest, "folder": str(folder)}
