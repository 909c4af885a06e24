"""An experiment's report as one self-contained HTML file to send to a colleague or keep with
a paper draft: the experiment's description, the table (final success, iterations to 80/90 %,
Table 5.1's figures where there are any), the configuration differences between the variants
and the figures per task (success rate and true
return, mean ± std over each variant's seeds; final success per variant; Table 5.1's figure
where there is one: backend/store/report_figures.py) as plotly figures, with plotly.js inlined so
the file opens anywhere, offline, with no server.

Made from `experiment_report`'s dict (the same numbers as the report page, its JSON and
CSV). Must not import FastAPI, torch or the learning code.
"""

from __future__ import annotations

import html
import math
from typing import Any

from backend.store.report_figures import report_figures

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


def report_html(report: dict[str, Any]) -> str:
    """The whole HTML document of an experiment report (plotly.js inlined once)."""
    experiment = report["experiment"]
    name = html.escape(experiment["name"])
    spec = experiment.get("spec", {})
    rows = "".join("<tr>" + "".join(f"<td>{_cell(row.get(k))}</td>" for k, _ in SHOWN) + "</tr>"
                   for row in report["table"])
    head = "".join(f"<th>{html.escape(label)}</th>" for _, label in SHOWN)
    figures = [fig.to_html(full_html=False, include_plotlyjs=i == 0,
                           config={"displaylogo": False})
               for i, (_, fig) in enumerate(report_figures(report))]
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
<h2>Figures</h2>
{"".join(figures)}
</body></html>
"""
