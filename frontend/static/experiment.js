/* One experiment's report (/experiments/{id}), all from GET /api/experiments/{id}/report:
 * the curves of each variant (and task) as mean ± std over its seeds per iteration (the
 * compare page's band traces, Dex.bandTraces), the results table (final success, iterations
 * to 80/90 %, wall-clock, Table 5.1's figure beside the thesis's), CSV/JSON downloads, the
 * learned reward maps of the AIRL variants side by side at one common iteration, and the
 * configuration differences. Refreshed every few seconds while runs are queued or running. */
import { Dex } from "/static/api.js";

(() => {
  const { api, el, clear, $, num, pct, duration, progressBar, plot, emptyPlot, plotText, reportError, bandTraces, yAxisFor, metricLabel } = Dex;
  const experimentId = parseInt(location.pathname.split("/").filter(Boolean).pop(), 10);
  const POLL_MS = 3000;
  let report = null;
  let mapsShown = null;

  function label(g, tasks) {
    return tasks.length > 1 ? `${g.variant} · ${g.task}` : g.variant;
  }

  function drawCurves() {
    const metric = $("#experiment-metric").value;
    const tasks = report.experiment.spec.tasks || [];
    const traces = [];
    report.groups.forEach((g, index) => {
      const c = g.curves;
      const points = c.iteration.map((iteration, k) => ({ iteration, x: iteration, y: c[`${metric}_mean`][k],
        std: c[`${metric}_std`][k], n: c.n[k] })).filter((p) => p.y !== null && p.y !== undefined);
      const n = g.runs.length;
      traces.push(...bandTraces({ id: `${g.variant}|${g.task}`, label: label(g, tasks), index }, points, n,
        metric === "success_rate" ? "%{y:.1%}" : "%{y:.4g}", { variant: g.variant, task: g.task }));
    });
    const div = $("#plot-experiment");
    if (!traces.some((t) => t.meta.role === "mean" && t.y.length)) {
      emptyPlot("experiment", div, metricLabel(metric), "No iterations recorded yet: the runs are queued or starting.");
      return;
    }
    plot("experiment", div, traces, { title: `${metricLabel(metric)} — mean ± std over runs`,
      uirevision: `experiment:${metric}`, hovermode: "closest", xaxis: { title: { text: "Iteration" } },
      yaxis: yAxisFor(metric), legend: { orientation: "v", x: 1.02, y: 1, yanchor: "top" } });
  }

  function pm(mean, std, fmt) {
    if (mean === null || mean === undefined) return "—";
    return `${fmt(mean)}${std !== null && std !== undefined ? ` ± ${fmt(std)}` : ""}`;
  }

  function iters(row, t) {
    // The median counts the runs that never got there as later than any that did, so it is
    // "—" until more than half of the ended runs have; the range is over the ones that did.
    const m = row[`iters_to_${t}_median`];
    const low = row[`iters_to_${t}_min`];
    const range = low === null ? "" : ` [${low}–${row[`iters_to_${t}_max`]}]`;
    return `${m === null ? "—" : num(m)}${range} (${row[`reached_${t}`]})`;
  }

  /* Under a fixed-reward row's figure: each learned reward's own figure over its policy seeds,
   * when some reward has several (the spread between rewards beside the spread of luck). */
  function bySource(row) {
    const sources = row.fixed_reward_by_source || [];
    if (!sources.some((s) => s.n > 1)) return null;
    return el("small", { class: "muted by-source" }, el("br"), "per reward: ",
      sources.map((s) => `#${s.run_id} ${pm(s.mean, s.std, (v) => num(v))} (n=${s.n})`).join(" · "));
  }

  /* Each run of a row, linked (its status as colour and title): a failed run's error is one
   * click away. */
  function runLinks(row) {
    const group = report.groups.find((g) => g.variant === row.variant && g.task === row.task);
    if (!group) return null;
    return el("small", { class: "run-links" }, el("br"), group.runs.map((x, i) => [i ? " " : "",
      el("a", { href: `/runs/${x.id}`, class: `status-${x.status}`, title: `seed ${x.seed}: ${x.status}` }, `#${x.id}`)]));
  }

  function drawTable() {
    // Table 5.1's columns: fixed-reward rows, and controls with return figures.
    const figured = (r) => r.fixed_reward_n !== null && r.fixed_reward_n !== undefined;
    const hasFixed = report.table.some(figured);
    const headers = ["Variant", "Task", "Algorithm", "Runs", "Final success", "Iterations to 80 %", "Iterations to 90 %", "Wall-clock (mean)"];
    if (hasFixed) headers.push("Table 5.1 figure (ours)", "Thesis", "Best mean return");
    const head = el("thead", {}, el("tr", {}, headers.map((h) => el("th", {}, h))));
    const rows = report.table.map((r) => el("tr", { dataset: { variant: r.variant, task: r.task } },
      el("td", {}, r.variant, r.reward_of_variant ? el("small", { class: "muted" }, ` (reward of ${r.reward_of_variant})`) : null),
      el("td", {}, r.task), el("td", {}, r.preset || r.algo),
      el("td", { class: "num", dataset: { col: "runs" } },
        el("span", { class: "counts" }, `${r.succeeded}/${r.runs}`, ["running", "queued", "failed", "cancelled"].map((s) => (r[s] ? ` · ${r[s]} ${s}` : ""))),
        runLinks(r)),
      el("td", { class: "num", dataset: { col: "final" } }, `${pm(r.final_success_mean, r.final_success_std, (v) => pct(v))} (n=${r.final_success_n})`),
      el("td", { class: "num" }, iters(r, 80)), el("td", { class: "num" }, iters(r, 90)),
      el("td", { class: "num" }, duration(r.wall_clock_s_mean)),
      hasFixed ? el("td", { class: "num", dataset: { col: "figure" } }, figured(r) ? `${pm(r.fixed_reward_return_mean, r.fixed_reward_return_std, (v) => num(v))} (n=${r.fixed_reward_n})` : "",
        bySource(r)) : null,
      hasFixed ? el("td", { class: "num thesis" }, r.thesis_value === null ? "" : num(r.thesis_value)) : null,
      hasFixed ? el("td", { class: "num", dataset: { col: "best-mean" }, title: "the best per-iteration mean true return (the other reading of the thesis's sentence)" }, figured(r) ? pm(r.fixed_reward_best_mean_return_mean, r.fixed_reward_best_mean_return_std, (v) => num(v)) : "") : null));
    clear($("#experiment-table"), head, el("tbody", {}, rows));
  }

  function drawDiff() {
    const diff = report.config_differences;
    const head = el("thead", {}, el("tr", {}, el("th", {}, "setting"), diff.rows.map((r) => el("th", {}, label(r, report.experiment.spec.tasks || [])))));
    const show = (v) => (v === null || v === undefined ? "—" : typeof v === "object" ? JSON.stringify(v) : String(v));
    const rows = diff.keys.map((k) => el("tr", { dataset: { key: k } }, el("th", {}, el("code", {}, k)), diff.rows.map((r) => el("td", {}, show(r.values[k])))));
    const none = diff.keys.length ? null : el("tr", {}, el("td", { class: "empty", colspan: diff.rows.length + 1 }, "The variants differ in nothing but their name."));
    clear($("#experiment-diff"), head, el("tbody", {}, rows, none));
  }

  async function drawMaps() {
    const maps = report.reward_maps;
    const panel = $("#experiment-maps-panel");
    if (!maps) {
      $("#experiment-maps-note").textContent = "Reward maps are drawn for AIRL variants on relocate, from their checkpoints; this experiment has none (yet).";
      clear($("#experiment-maps"));
      return;
    }
    const key = JSON.stringify(maps);
    if (key === mapsShown) return;
    mapsShown = key;
    panel.classList.remove("hidden");
    $("#experiment-maps-note").textContent = maps.iteration === null
      ? "The variants have no checkpoint iteration in common yet: each map is at its run's latest."
      : `The learned state reward g of one run per AIRL variant, all at iteration ${maps.iteration} (object offset from the target, xy plane at the target height).`;
    const cells = maps.runs.map((m, i) => el("div", { class: "panel" }, el("div", { class: "plot square", id: `plot-map-${i}` })));
    clear($("#experiment-maps"), cells);
    await Promise.all(maps.runs.map(async (m, i) => {
      try {
        const body = await api(`/api/runs/${m.run_id}/reward-map?iteration=${m.iteration}`);
        const xy = body.heatmap;
        plot(`experiment-map-${i}`, $(`#plot-map-${i}`), [{ type: "heatmap", name: "learned reward", x: xy.x, y: xy.y, z: xy.values,
          colorscale: "Viridis", meta: { variant: m.variant, run: m.run_id, iteration: body.iteration },
          hovertemplate: "Δx %{x:.3f} m, Δy %{y:.3f} m<br>learned reward %{z:.4g}<extra></extra>" }],
        { title: `${plotText(m.variant)} — run #${m.run_id}, iteration ${body.iteration}`, hovermode: "closest",
          xaxis: { title: { text: "object − target x (m)" } }, yaxis: { title: { text: "object − target y (m)" }, scaleanchor: "x" } });
      } catch (error) {
        reportError(error, `reward map of run ${m.run_id}`);
      }
    }));
  }

  function drawHead() {
    const x = report.experiment;
    $("#crumb").textContent = `#${x.id}`;
    $("#experiment-title").textContent = x.name;
    document.title = `${x.name} · DexStudio`;
    const c = x.status_counts;
    clear($("#experiment-head"), el("p", {}, x.spec.description || ""),
      el("p", { class: "muted" }, `${x.runs} runs: `, Object.entries(c).map(([s, n]) => el("span", { class: `badge status-${s}` }, `${n} ${s}`)),
        ` · tasks ${(x.spec.tasks || []).join(", ")} · seeds ${Dex.experimentSeeds(x.spec)} · launched by ${x.owner || "—"}`));
    const p = report.progress;
    if (p && p.iterations_done < p.iterations_total) {
      // A sweep runs for hours: how far it is, and its time left at its recent pace.
      $("#experiment-head").append(el("p", { class: "muted", id: "experiment-progress" },
        progressBar(p.iterations_done / p.iterations_total, `${p.iterations_done} / ${p.iterations_total} iterations`), " ",
        p.stalled ? "none written lately: is a worker running (dexstudio worker)?"
          : p.eta_s === null ? "too few written yet for a pace"
            : `about ${duration(p.eta_s)} left at the recent pace (${Math.round(p.iterations_per_hour)} iterations per hour)`));
    }
    $("#compare-link").href = `/compare?groups=${report.groups.map((g) => g.group_id).join(",")}`;
  }

  async function refresh() {
    try {
      report = await api(`/api/experiments/${experimentId}/report`);
    } catch (error) {
      reportError(error, "loading the report");
      document.body.dataset.ready = "1";
      return;
    }
    drawHead();
    drawCurves();
    drawTable();
    drawDiff();
    await drawMaps();
    $("#experiment-updated").textContent = `updated ${new Date().toLocaleTimeString()}`;
    document.body.dataset.ready = "1";
    const c = report.experiment.status_counts;
    if ((c.queued || 0) + (c.running || 0) > 0) setTimeout(refresh, POLL_MS);
    else document.body.dataset.finished = "1";
  }

  document.addEventListener("DOMContentLoaded", () => {
    $("#download-csv").href = `/api/experiments/${experimentId}/report?format=csv`;
    $("#download-json").href = `/api/experiments/${experimentId}/report?format=json`;
    $("#download-html").href = `/api/experiments/${experimentId}/report?format=html`;
    $("#download-json").setAttribute("download", `experiment-${experimentId}.json`);
    $("#experiment-metric").addEventListener("change", () => report && drawCurves());
    refresh();
  });
})();
