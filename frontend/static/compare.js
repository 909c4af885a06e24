/* Compare page (/compare?runs=1,2&groups=g1,g2): curves of several runs overlaid. Runs of one
 * group (the seeds of one configuration) are drawn as mean ± std over seeds (N in the legend),
 * optionally with every run; EMA smoothing (applied per run, before averaging); x-axis
 * iteration / samples / wall time; a table of the configuration differences; CSV export of
 * exactly the plotted numbers. Active runs update live (server-sent events) without
 * resetting zoom or legend choices.
 *
 * Seeds are aligned by iteration: with samples or wall time on the x-axis, a group's point
 * sits at the mean x of its runs at that iteration. */
import { Dex } from "/static/api.js";

(() => {
  const { api, el, clear, $, pct, statusBadge, plot, emptyPlot, color, plotText, flash, reportError,
    METRICS, X_AXES, metricLabel, yAxisFor, bandTraces } = Dex;
  const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);
  const MAX_STREAMS = 4; // browsers allow ~6 connections per host over HTTP/1.1
  const POLL_MS = 3000;

  const controls = () => $("#compare-controls").elements;
  let runs = []; // run records, grouped order
  const metrics = new Map(); // run id → metric rows
  const streams = new Map(); // run id → Dex.runStream
  let groups = []; // [{id, label, runs: [run]}]
  let plotted = []; // series drawn last: for the CSV
  let pollTimer = null;
  const live = { metricEvents: 0, streams: 0 };
  window.__dexLive = live;

  // ------------------------------------------------------------------ parameters
  function ids(text) {
    return text.split(",").map((s) => s.trim()).filter(Boolean);
  }

  function readUrl() {
    const q = Dex.query();
    const c = controls();
    c.runs.value = q.get("runs") || "";
    c.groups.value = q.get("groups") || "";
    c.x.value = X_AXES[q.get("x")] ? q.get("x") : "iteration";
    c.smooth.value = q.get("smooth") || "0";
    c.mode.value = ["band", "band+runs", "runs"].includes(q.get("mode")) ? q.get("mode") : "band";
    $("#smooth-value").textContent = c.smooth.value;
    return q.get("metric") || "success_rate";
  }

  function writeUrl() {
    const c = controls();
    Dex.setQuery({ runs: c.runs.value.replace(/\s+/g, ""), groups: c.groups.value.replace(/\s+/g, ""),
      metric: c.metric.value === "success_rate" ? "" : c.metric.value, x: c.x.value === "iteration" ? "" : c.x.value,
      smooth: Number(c.smooth.value) ? c.smooth.value : "", mode: c.mode.value === "band" ? "" : c.mode.value });
  }

  // ------------------------------------------------------------------ maths
  /** Exponential moving average s_t = w·s_{t−1} + (1−w)·y_t over the non-null values. */
  function ema(values, weight) {
    if (!weight) return values.slice();
    let s = null;
    return values.map((v) => {
      if (v === null || v === undefined) return null;
      s = s === null ? v : weight * s + (1 - weight) * v;
      return s;
    });
  }

  function meanStd(values) {
    const n = values.length;
    const mean = values.reduce((a, b) => a + b, 0) / n;
    const variance = values.reduce((a, b) => a + (b - mean) ** 2, 0) / n;
    return [mean, Math.sqrt(variance)];
  }

  /** One run's plotted points: [{iteration, x, y}] with the metric present, y smoothed. */
  function runPoints(run, metric, xk, weight) {
    const rows = (metrics.get(run.id) || []).filter((r) => r[metric] !== null && r[metric] !== undefined);
    const ys = ema(rows.map((r) => r[metric]), weight);
    return rows.map((r, i) => ({ iteration: r.iteration, x: r[X_AXES[xk].key], y: ys[i] }));
  }

  function aggregate(perRun) {
    const byIteration = new Map();
    for (const points of perRun) {
      for (const p of points) {
        if (!byIteration.has(p.iteration)) byIteration.set(p.iteration, []);
        byIteration.get(p.iteration).push(p);
      }
    }
    return [...byIteration.entries()].sort((a, b) => a[0] - b[0]).map(([iteration, ps]) => {
      const [mean, std] = meanStd(ps.map((p) => p.y));
      const xs = ps.map((p) => p.x).filter((x) => x !== null && x !== undefined);
      return { iteration, x: xs.length ? xs.reduce((a, b) => a + b, 0) / xs.length : null, y: mean, std, n: ps.length };
    });
  }

  // ------------------------------------------------------------------ grouping and labels
  function flatConfig(run) {
    const out = { algo: run.algo, task: run.task, preset: run.preset || "—",
      demos: `${run.demo_selector || "—"} (${run.demo_ids.length})` };
    for (const [k, v] of Object.entries(run.task_overrides || {})) out[`task.${k}`] = v;
    for (const [k, v] of Object.entries(run.config)) out[k] = v;
    return out;
  }

  function show(value) {
    return value === null || value === undefined ? "—" : typeof value === "object" ? JSON.stringify(value) : String(value);
  }

  function differingKeys(configs, { skipSeed = false } = {}) {
    const keys = new Set(configs.flatMap((c) => Object.keys(c)));
    return [...keys].filter((k) => !(skipSeed && k === "seed"))
      .filter((k) => new Set(configs.map((c) => show(c[k]))).size > 1).sort();
  }

  function buildGroups() {
    const byGroup = new Map();
    for (const run of runs) {
      if (!byGroup.has(run.group_id)) byGroup.set(run.group_id, []);
      byGroup.get(run.group_id).push(run);
    }
    groups = [...byGroup.entries()].map(([id, members]) => ({ id, runs: members.sort((a, b) => a.seed - b.seed || a.id - b.id) }));
    const firstConfigs = groups.map((g) => flatConfig(g.runs[0]));
    const keys = differingKeys(firstConfigs, { skipSeed: true }).slice(0, 3);
    for (const [i, g] of groups.entries()) {
      const r = g.runs[0];
      const base = r.name || r.preset || r.algo;
      const diff = keys.filter((k) => !["algo", "preset"].includes(k) || !r.name).map((k) => `${k}=${show(firstConfigs[i][k])}`).join(", ");
      g.label = `${base}${diff ? ` · ${diff}` : ""} [${g.id.slice(0, 6)}]`;
      g.index = i;
    }
  }

  // ------------------------------------------------------------------ drawing
  function series() {
    const c = controls();
    const metric = c.metric.value;
    const xk = c.x.value;
    const weight = Number(c.smooth.value) || 0;
    const mode = c.mode.value;
    const out = [];
    for (const g of groups) {
      const perRun = g.runs.map((r) => runPoints(r, metric, xk, weight));
      if (mode !== "runs") {
        out.push({ role: "mean", group: g, n: g.runs.length, points: aggregate(perRun) });
      }
      if (mode !== "band") {
        g.runs.forEach((r, i) => out.push({ role: "run", group: g, run: r, n: 1, points: perRun[i] }));
      }
    }
    return out;
  }

  function traces(list) {
    const c = controls();
    const metric = c.metric.value;
    const xk = c.x.value;
    const percent = METRICS[metric] && METRICS[metric].percent;
    const yFmt = percent ? "%{y:.1%}" : "%{y:.4g}";
    const out = [];
    for (const s of list) {
      const g = s.group;
      const xs = s.points.map((p) => p.x);
      if (s.role === "mean") {
        out.push(...bandTraces(g, s.points, s.n, yFmt, { runs: g.runs.map((r) => r.id) }));
      } else {
        const r = s.run;
        out.push({ name: `#${r.id} seed ${r.seed} · ${plotText(g.label)}`, uid: `run-${r.id}`, x: xs, y: s.points.map((p) => p.y),
          customdata: s.points.map((p) => p.iteration), mode: "lines", legendgroup: g.id,
          line: { color: color(g.index), width: 1.2, dash: "dot" }, opacity: c.mode.value === "runs" ? 1 : 0.6,
          meta: { role: "run", group: g.id, run: r.id, seed: r.seed },
          hovertemplate: `#${r.id} (seed ${r.seed}): ${yFmt} · iteration %{customdata}<extra></extra>` });
      }
    }
    return out;
  }

  function draw() {
    const c = controls();
    const metric = c.metric.value;
    const xk = c.x.value;
    const div = $("#plot-compare");
    if (!groups.length) {
      emptyPlot("compare", div, "Compare runs", "Give run ids or group ids above (e.g. from the Runs page).");
      plotted = [];
      return;
    }
    plotted = series();
    const total = groups.reduce((n, g) => n + g.runs.length, 0);
    plot("compare", div, traces(plotted), {
      title: `${metricLabel(metric)} — ${groups.length} group(s), ${total} run(s)${Number(c.smooth.value) ? `, EMA ${c.smooth.value}` : ""}`,
      uirevision: `compare:${metric}:${xk}`, hovermode: "closest",
      xaxis: { title: { text: X_AXES[xk].label }, dtick: xk === "iteration" && maxIteration() <= 12 ? 1 : undefined },
      yaxis: yAxisFor(metric),
      legend: { orientation: "v", x: 1.02, y: 1, yanchor: "top" }, margin: { r: 20 },
    });
    $("#compare-note").textContent = "Bands: mean ± standard deviation over the seeds of a group (population std), aligned by iteration; " +
      "smoothing is applied to each run before averaging." + (xk !== "iteration" ? " With this x-axis a group's point sits at its runs' mean x at that iteration." : "");
  }

  function maxIteration() {
    let most = 0;
    for (const rows of metrics.values()) if (rows.length) most = Math.max(most, rows[rows.length - 1].iteration);
    return most;
  }

  let drawPending = false;
  function scheduleDraw() {
    if (drawPending) return;
    drawPending = true;
    setTimeout(() => { drawPending = false; draw(); }, 80);
  }

  // ------------------------------------------------------------------ tables
  function renderRunsTable() {
    const head = el("thead", {}, el("tr", {}, ["Run", "Group", "Seed", "Status", "Algorithm", "Task", "Iterations", "Best success", "Last success"]
      .map((h) => el("th", {}, h))));
    const body = el("tbody", {}, groups.flatMap((g) => g.runs.map((r) => el("tr", { dataset: { runId: r.id } },
      el("td", {}, el("a", { href: `/runs/${r.id}` }, `#${r.id}`)),
      el("td", {}, el("span", { class: "badge", style: `background:${color(g.index, 0.18)}` }, g.label)),
      el("td", { class: "num" }, r.seed), el("td", {}, statusBadge(r.status)), el("td", {}, r.algo), el("td", {}, r.task),
      el("td", { class: "num" }, `${(metrics.get(r.id) || []).length} / ${r.iterations}`),
      el("td", { class: "num" }, pct(r.best_success)), el("td", { class: "num" }, pct(r.last_success))))));
    clear($("#compare-runs"), head, body);
  }

  function renderDiffTable() {
    const ordered = groups.flatMap((g) => g.runs);
    const configs = ordered.map((r) => ({ ...flatConfig(r), seed: r.seed }));
    const keys = differingKeys(configs);
    const head = el("thead", {}, el("tr", {}, el("th", {}, "setting"), ordered.map((r) => el("th", {}, el("a", { href: `/runs/${r.id}` }, `#${r.id}`)))));
    const rows = keys.map((k) => el("tr", { dataset: { key: k } }, el("th", {}, el("code", {}, k)),
      configs.map((cfg) => el("td", { class: show(cfg[k]) !== show(configs[0][k]) ? "diff" : "" }, show(cfg[k])))));
    const note = keys.length === 0 ? el("tr", {}, el("td", { class: "empty", colspan: ordered.length + 1 },
      ordered.length ? "The compared runs have identical configurations." : "No runs.")) : null;
    clear($("#compare-diff"), head, el("tbody", {}, rows, note));
  }

  // ------------------------------------------------------------------ CSV
  // Text that a spreadsheet would run as a formula (=, +, -, @, tab, CR first) gets a leading
  // ' (OWASP), as the server's CSVs do (backend/core/csv_table.py); numbers stay numbers.
  function csvCell(value) {
    if (value === null || value === undefined) return "";
    let text = String(value);
    if (typeof value !== "number" && /^[=+\-@\t\r]/.test(text)
        && !/^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$/.test(text)) text = `'${text}`;
    return /[",\n\r]/.test(text) ? `"${text.replace(/"/g, '""')}"` : text;
  }

  /** Curves the user hid with a legend click are not "plotted". */
  function hiddenUids() {
    const data = $("#plot-compare").data || [];
    return new Set(data.filter((t) => t.visible === "legendonly" || t.visible === false).map((t) => t.uid));
  }

  /** The plotted numbers: one line per point of every visible mean and run curve. */
  function csvText() {
    const c = controls();
    const header = ["metric", "x_axis", "smoothing", "series", "role", "group_id", "run_id", "seed", "n", "iteration", "x", "y", "y_std"];
    const lines = [header.join(",")];
    const hidden = hiddenUids();
    for (const s of plotted) {
      if (hidden.has(s.role === "mean" ? `mean-${s.group.id}` : `run-${s.run.id}`)) continue;
      const label = s.role === "mean" ? `${s.group.label} (N=${s.n})` : `#${s.run.id} seed ${s.run.seed}`;
      for (const p of s.points) {
        lines.push([c.metric.value, c.x.value, Number(c.smooth.value) || 0, label, s.role, s.group.id,
          s.role === "run" ? s.run.id : "", s.role === "run" ? s.run.seed : "", p.n ?? 1, p.iteration,
          p.x, p.y, s.role === "mean" ? p.std : ""].map(csvCell).join(","));
      }
    }
    return `${lines.join("\n")}\n`;
  }

  // ------------------------------------------------------------------ loading and live updates
  function fillMetricSelect(preferred) {
    const select = controls().metric;
    const present = new Set();
    for (const rows of metrics.values()) for (const r of rows) for (const [k, v] of Object.entries(r)) if (v !== null) present.add(k);
    const keys = Object.keys(METRICS).filter((k) => present.has(k) || k === "success_rate");
    const current = select.value || preferred;
    clear(select, keys.map((k) => el("option", { value: k }, metricLabel(k))));
    select.value = keys.includes(current) ? current : "success_rate";
  }

  function addRows(runId, rows) {
    const have = metrics.get(runId) || [];
    for (const row of rows) {
      const last = have.length ? have[have.length - 1].iteration : -1;
      if (row.iteration <= last) have.splice(have.findIndex((r) => r.iteration >= row.iteration));
      have.push(row);
    }
    metrics.set(runId, have);
  }

  function stopLive() {
    for (const s of streams.values()) s.close();
    streams.clear();
    clearTimeout(pollTimer);
    live.streams = 0;
  }

  function lastIteration(runId) {
    const rows = metrics.get(runId) || [];
    return rows.length ? rows[rows.length - 1].iteration : -1;
  }

  function replaceRun(fresh) {
    const i = runs.findIndex((r) => r.id === fresh.id);
    if (i >= 0) runs[i] = fresh;
    for (const g of groups) g.runs = g.runs.map((r) => (r.id === fresh.id ? fresh : r));
  }

  function stream(run) {
    const done = () => {
      streams.delete(run.id);
      live.streams = streams.size;
    };
    streams.set(run.id, Dex.runStream(run.id, {
      after: () => lastIteration(run.id),
      onMetric: (row) => {
        live.metricEvents += 1;
        addRows(run.id, [row]);
        scheduleDraw();
      },
      onStatus: (fresh) => {
        replaceRun(fresh);
        renderRunsTable();
      },
      onEnd: done,
      onBroken: () => {
        done();
        setTimeout(() => { if (!TERMINAL.has((runs.find((r) => r.id === run.id) || run).status)) poll(); }, 1500);
      },
    }));
    live.streams = streams.size;
  }

  /** Runs without a stream are polled (and a broken stream falls back here). */
  async function poll() {
    clearTimeout(pollTimer);
    const active = runs.filter((r) => !TERMINAL.has(r.status) && !streams.has(r.id));
    if (!active.length) return;
    try {
      const list = await api(`/api/runs?ids=${active.map((r) => r.id).join(",")}`);
      for (const fresh of list.runs) replaceRun(fresh);
      await Promise.all(active.map(async (r) => {
        const body = await api(`/api/runs/${r.id}/metrics?after=${lastIteration(r.id)}`);
        addRows(r.id, body.metrics);
      }));
      renderRunsTable();
      scheduleDraw();
    } catch (error) {
      reportError(error, "refreshing");
    }
    pollTimer = setTimeout(poll, POLL_MS);
  }

  async function load(preferredMetric) {
    stopLive();
    const c = controls();
    const runIds = ids(c.runs.value).map((x) => parseInt(x, 10)).filter((x) => !Number.isNaN(x));
    const groupIds = ids(c.groups.value);
    const found = new Map();
    try {
      const lists = await Promise.all([
        runIds.length ? api(`/api/runs?ids=${runIds.join(",")}&limit=1000`) : { runs: [] },
        ...groupIds.map((g) => api(`/api/runs?group=${encodeURIComponent(g)}&limit=1000`))]);
      for (const list of lists) for (const r of list.runs) found.set(r.id, r);
      const missing = runIds.filter((i) => !found.has(i));
      if (missing.length) flash(`No such run(s): ${missing.join(", ")}`, "error");
      const emptyGroups = groupIds.filter((g, i) => lists[i + 1].runs.length === 0);
      if (emptyGroups.length) flash(`No runs in group(s): ${emptyGroups.join(", ")}`, "error");
      runs = [...found.values()].sort((a, b) => a.id - b.id);
      metrics.clear();
      await Promise.all(runs.map(async (r) => {
        const body = await api(`/api/runs/${r.id}/metrics`);
        metrics.set(r.id, body.metrics);
      }));
    } catch (error) {
      reportError(error, "loading runs");
      return;
    }
    buildGroups();
    fillMetricSelect(preferredMetric);
    writeUrl();
    draw();
    renderRunsTable();
    renderDiffTable();
    const active = runs.filter((r) => !TERMINAL.has(r.status));
    active.slice(0, MAX_STREAMS).forEach(stream);
    if (active.length > MAX_STREAMS) pollTimer = setTimeout(poll, POLL_MS);
    document.body.dataset.ready = "1";
  }

  document.addEventListener("DOMContentLoaded", () => {
    const preferred = readUrl();
    const form = $("#compare-controls");
    form.addEventListener("submit", (e) => e.preventDefault());
    form.addEventListener("change", (event) => {
      if (["runs", "groups"].includes(event.target.name)) {
        load(controls().metric.value);
        return;
      }
      writeUrl();
      draw();
    });
    controls().smooth.addEventListener("input", () => {
      $("#smooth-value").textContent = controls().smooth.value;
      writeUrl();
      scheduleDraw();
    });
    $("#export-csv").addEventListener("click", () => {
      if (!plotted.length) { flash("Nothing is plotted.", "error"); return; }
      const c = controls();
      Dex.downloadText(`compare-${c.metric.value}-by-${c.x.value}.csv`, csvText());
    });
    load(preferred);
  });

  window.__dexCompare = { csv: () => csvText(), ema, aggregate };
})();
