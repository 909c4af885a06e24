"""An experiment's report as one self-contained HTML file to send to a colleague or keep with
a paper draft: the experiment's description, the table (final success, iterations to 80/90 %,
Table 5.1's figures where there are any), the configuration differences between the variants
and the curves per task (success rate and true
return, mean ± std over each variant's seeds) as plotly figures, with plotly.js inlined so
the file opens anywhere, offline, with no server.

Made from `experiment_report`'s dict (the same numbers as the report page, its JSON and
CSV). Must not import FastAPI, torch or the learning code.
"""

from __future__ import annotations

import html
import math
from typing import Any

#: Table columns shown (the CSV has them all), with their headings.
SHOWN = (("variant", "variant"), ("task", "task"), ("runs", "runs"),
         ("succeeded", "finished"), ("final_success_mean", "final success"),
         ("final_success_std", "± std"), ("final_success_n", "n"),
         ("iters_to_90_median", "to 90 %: median"), ("reached_90", "reached 90 %"),
         ("iters_to_80_median", "to 80 %: median"), ("fixed_reward_return_mean", "Table 5.1"),
         ("thesis_value", "thesis"))


def _cell(value: Any) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}"
    return html.escape(str(value))


def _figure(groups: list[dict[str, Any]], task: str, key: str, title: str,
            percent: bool) -> Any:
    import plotly.graph_objects as go

    fig = go.Figure()
    palette = ["#0969da", "#cf222e", "#1a7f37", "#8250df", "#bf8700", "#0a3069", "#d1242f"]
    for i, group in enumerate(g for g in groups if g["task"] == task):
        c = group["curves"]
        xs, mean, std = c["iteration"], c[f"{key}_mean"], c[f"{key}_std"]
        if not xs:
            continue
        colour = palette[i % len(palette)]
        upper = [m + s if m is not None and s is not None else None for m, s in zip(mean, std, strict=True)]
        lower = [m - s if m is not None and s is not None else None for m, s in zip(mean, std, strict=True)]
        fig.add_scatter(x=xs, y=upper, mode="lines", line={"width": 0, "color": colour},
                        showlegend=False, hoverinfo="skip")
        fig.add_scatter(x=xs, y=lower, mode="lines", line={"width": 0, "color": colour},
                        fill="tonexty", opacity=0.2, showlegend=False, hoverinfo="skip")
        fig.add_scatter(x=xs, y=mean, mode="lines", line={"color": colour, "width": 2},
                        name=f"{group['variant']} (N={max(c['n'], default=0)})",
                        customdata=c["n"],
                        hovertemplate="iteration %{x}: %{y:.3g} (n=%{customdata})<extra></extra>")
    fig.update_layout(title=f"{title} — {task}", template="plotly_white", height=380,
                      margin={"l": 60, "r": 20, "t": 50, "b": 45},
                      xaxis_title="iteration", yaxis_title=title,
                      legend={"orientation": "h", "y": -0.25})
    if percent:
        fig.update_yaxes(tickformat=".0%", range=[-0.02, 1.02])
    return fig


def report_html(report: dict[str, Any]) -> str:
    """The whole HTML document of an experiment report (plotly.js inlined once)."""
    experiment = report["experiment"]
    name = html.escape(experiment["name"])
    spec = experiment.get("spec", {})
    rows = "".join("<tr>" + "".join(f"<td>{_cell(row.get(k))}</td>" for k, _ in SHOWN) + "</tr>"
                   for row in report["table"])
    head = "".join(f"<th>{html.escape(label)}</th>" for _, label in SHOWN)
    figures, first = [], True
    for task in dict.fromkeys(g["task"] for g in report["groups"]):
        for key, title, percent in (("success_rate", "success rate (mean action)", True),
                                    ("return_mean", "true return (training episodes)", False)):
            fig = _figure(report["groups"], task, key, title, percent)
            figures.append(fig.to_html(full_html=False, include_plotlyjs=first,
                                       config={"displaylogo": False}))
            first = False
    differences = report.get("config_differences") or {"keys": [], "rows": []}
    if differences["keys"]:
        diff_head = "".join(f"<th>{html.escape(k)}</th>" for k in ["variant", "task", *differences["keys"]])
        diff_rows = "".join(
            "<tr>" + f"<td>{html.escape(r['variant'])}</td><td>{html.escape(r['task'])}</td>"
            + "".join(f"<td>{_cell(r['values'].get(k))}</td>" for k in differences["keys"]) + "</tr>"
            for r in differences["rows"])
        config_section = (f"<h2>Configuration differences</h2><table><thead><tr>{diff_head}"
                          f"</tr></thead><tbody>{diff_rows}</tbody></table>")
    else:
        config_section = "<h2>Configuration differences</h2><p class=\"muted\">none: the variants share every setting</p>"
    progress = report.get("progress") or {}
    done = progress.get("iterations_done")
    total = progress.get("iterations_total")
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{name} · DexStudio report</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2rem auto; max-width: 1100px; color: #1f2328; }}
table {{ border-collapse: collapse; width: 100%; font-size: 0.9rem; margin: 1rem 0; }}
th, td {{ border-bottom: 1px solid #d0d7de; padding: 0.3rem 0.5rem; text-align: right; }}
th:first-child, td:first-child, th:nth-child(2), td:nth-child(2) {{ text-align: left; }}
.muted {{ color: #656d76; }}
</style></head><body>
<h1>{name}</h1>
<p>{html.escape(experiment.get("description") or spec.get("description") or "")}</p>
<p class="muted">experiment {experiment["id"]} · created {html.escape(str(experiment.get("created_at", "")))}
 · {done if done is not None else "?"} of {total if total is not None else "?"} iterations run ·
 seeds {html.escape(", ".join(map(str, spec.get("seeds", []))))} · a DexStudio experiment report:
 the numbers are those of its report page, JSON and CSV.</p>
<h2>Table</h2>
<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>
<p class="muted">Final success: the mean-action evaluation after each run's last iteration,
over the runs that finished. Iterations to 90 %: the median over the ended runs, a run that
never got there counting as later than any that did (— unless more than half did).</p>
{config_section}
<h2>Curves</h2>
{"".join(figures)}
</body></html>
"""
