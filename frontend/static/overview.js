/* Overview page: demo counts per task and source, demo success ratio, active and recent runs
 * (active runs refresh every few seconds). */
import { Dex } from "/static/api.js";

(() => {
  const { api, el, clear, $, num, pct, when, statusBadge, progressBar, plot, emptyPlot, color, plotText } = Dex;
  const REFRESH_MS = 4000;

  function runRow(run) {
    return el("tr", { dataset: { runId: run.id } },
      el("td", {}, el("a", { href: `/runs/${run.id}` }, `#${run.id}`)),
      el("td", {}, run.name || run.preset || run.algo),
      el("td", {}, run.algo), el("td", {}, run.task),
      el("td", {}, statusBadge(run.status)),
      el("td", {}, progressBar(run.progress, `${Math.max(0, run.iteration)} / ${run.iterations}`)),
      el("td", { class: "num" }, pct(run.best_success)),
      el("td", {}, when(run.created_at)));
  }

  function runTable(table, runs, emptyText) {
    const head = el("thead", {}, el("tr", {}, ["Run", "Name", "Algorithm", "Task", "Status",
      "Progress", "Best success", "Created"].map((h) => el("th", {}, h))));
    const body = el("tbody", {}, runs.length ? runs.map(runRow)
      : el("tr", {}, el("td", { class: "empty", colspan: 8 }, emptyText)));
    clear(table, head, body);
  }

  function summarise(rows) {
    const tasks = new Map();
    for (const row of rows) {
      const t = tasks.get(row.task) || { task: row.task, demos: 0, successes: 0, unknown: 0, sources: {} };
      t.demos += row.demos;
      t.successes += row.successes || 0;
      t.unknown += row.unknown || 0;
      t.sources[row.source] = (t.sources[row.source] || 0) + row.demos;
      tasks.set(row.task, t);
    }
    return [...tasks.values()];
  }

  function ratio(successes, demos, unknown) {
    const known = demos - unknown;
    return known > 0 ? successes / known : null;
  }

  function renderDemos(summary) {
    const tasks = summarise(summary.rows);
    const totalSuccess = tasks.reduce((n, t) => n + t.successes, 0);
    const totalUnknown = tasks.reduce((n, t) => n + t.unknown, 0);
    return { tasks, totalSuccess, totalUnknown };
  }

  function drawDemoPlots(summary, tasks) {
    const sources = [...new Set(summary.rows.map((r) => r.source))];
    if (!tasks.length) {
      emptyPlot("demos-per-task", $("#plot-demos-per-task"), "Demonstrations per task",
        "No demonstrations yet: record some in the studio or upload a file on the Demos page.");
      emptyPlot("demo-success", $("#plot-demo-success"), "Demo success ratio per task", "No demonstrations yet.");
      return;
    }
    plot("demos-per-task", $("#plot-demos-per-task"), sources.map((source, i) => ({
      type: "bar", name: plotText(source), x: tasks.map((t) => t.task),
      y: tasks.map((t) => t.sources[source] || 0), marker: { color: color(i) },
      hovertemplate: `%{x}: %{y} demos from ${plotText(source)}<extra></extra>`,
    })), {
      title: "Demonstrations per task (by source)", barmode: "stack", hovermode: "closest",
      xaxis: { title: { text: "task" } }, yaxis: { title: { text: "demonstrations" } },
    });
    plot("demo-success", $("#plot-demo-success"), [{
      type: "bar", name: "success ratio", x: tasks.map((t) => t.task),
      y: tasks.map((t) => ratio(t.successes, t.demos, t.unknown)),
      customdata: tasks.map((t) => [t.successes, t.demos - t.unknown, t.unknown]),
      marker: { color: color(2) },
      hovertemplate: "%{x}: %{y:.0%} (%{customdata[0]} of %{customdata[1]} with a known outcome; %{customdata[2]} unknown)<extra></extra>",
    }], {
      title: "Demo success ratio per task", hovermode: "closest", showlegend: false,
      xaxis: { title: { text: "task" } },
      yaxis: { title: { text: "successful demos" }, tickformat: ".0%", range: [0, 1] },
    });
  }

  function drawSummaryTable(summary) {
    const head = el("thead", {}, el("tr", {}, ["Task", "Source", "Demos", "Successful", "Unknown",
      "Success ratio", ""].map((h, i) => el("th", { class: i >= 2 && i <= 5 ? "num" : "" }, h))));
    const rows = summary.rows.map((r) => el("tr", {},
      el("td", {}, r.task), el("td", {}, r.source),
      el("td", { class: "num" }, num(r.demos)), el("td", { class: "num" }, num(r.successes || 0)),
      el("td", { class: "num" }, num(r.unknown || 0)),
      el("td", { class: "num" }, pct(ratio(r.successes || 0, r.demos, r.unknown || 0))),
      el("td", {}, el("a", { href: `/demos?task=${encodeURIComponent(r.task)}&source=${encodeURIComponent(r.source)}` }, "browse"))));
    clear($("#summary-table"), head, el("tbody", {}, rows.length ? rows
      : el("tr", {}, el("td", { class: "empty", colspan: 7 }, "No demonstrations stored."))));
  }

  function card(value, label, href) {
    const inner = [el("div", { class: "value" }, value), el("div", { class: "label" }, label)];
    return href ? el("a", { class: "card", href }, inner) : el("div", { class: "card" }, inner);
  }

  let demoInfo = null;

  async function loadDemos() {
    const summary = await api("/api/demos/summary");
    const { tasks, totalSuccess, totalUnknown } = renderDemos(summary);
    drawDemoPlots(summary, tasks);
    drawSummaryTable(summary);
    demoInfo = { total: summary.total, tasks: tasks.length, success: ratio(totalSuccess, summary.total, totalUnknown) };
  }

  function workerState(w) {
    if (w.state === "running") return "running";
    const next = w.next_start_in_s === null ? "" : ` (next start in ${Math.ceil(w.next_start_in_s)} s)`;
    return `${w.state}${next}`;
  }

  // The workers `dexstudio serve` supervises; one that keeps dying at start is called out,
  // with what it last wrote to stderr, so nobody waits on a queue that nothing consumes.
  function drawWorkers(pool) {
    $("#workers-panel").hidden = !pool.supervised;
    if (!pool.supervised) return;
    const head = el("thead", {}, el("tr", {}, ["Worker", "PID", "State", "Restarts",
      "Last exit", "Last error"].map((h) => el("th", {}, h))));
    const rows = pool.workers.map((w) => el("tr", { dataset: { workerState: w.state } },
      el("td", {}, `#${w.index}`), el("td", {}, w.pid === null ? "—" : String(w.pid)),
      el("td", {}, el("span", { class: `badge status-${w.state === "running" ? "running" : "failed"}` }, workerState(w))),
      el("td", { class: "num" }, num(w.restarts)),
      el("td", {}, w.last_exit_code === null ? "—" : String(w.last_exit_code)),
      el("td", {}, el("code", {}, w.last_error.length ? w.last_error[w.last_error.length - 1] : ""))));
    clear($("#workers"), head, el("tbody", {}, rows));
    const failing = pool.workers.filter((w) => w.state === "failing");
    const alert = $("#workers-alert");
    alert.hidden = failing.length === 0;
    alert.textContent = failing.length ? `${failing.length} local worker(s) keep failing at start: queued runs will not start until this is fixed. Last error: ${failing[0].last_error.slice(-1)[0] || "(no output)"}` : "";
  }

  async function loadRuns() {
    const [running, queued, recent, pool] = await Promise.all([
      api("/api/runs?status=running&limit=100"), api("/api/runs?status=queued&limit=100"),
      api("/api/runs?limit=10"), api("/api/workers")]);
    drawWorkers(pool);
    const active = [...running.runs, ...queued.runs];
    runTable($("#active-runs"), active, "No run is queued or running.");
    runTable($("#recent-runs"), recent.runs, "No runs yet.");
    $("#active-updated").textContent = `updated ${new Date().toLocaleTimeString()}`;
    const cards = [
      card(num(demoInfo ? demoInfo.total : 0), "demonstrations", "/demos"),
      card(num(demoInfo ? demoInfo.tasks : 0), "tasks with demos"),
      card(pct(demoInfo ? demoInfo.success : null), "of demos succeed"),
      card(num(running.count), "runs running", "/runs?status=running"),
      card(num(queued.count), "runs queued", "/runs?status=queued"),
    ];
    clear($("#cards"), cards);
    document.body.dataset.ready = "1";
  }

  async function refresh() {
    try {
      await loadRuns();
    } catch (error) {
      Dex.reportError(error, "refreshing runs");
    }
    setTimeout(refresh, REFRESH_MS);
  }

  document.addEventListener("DOMContentLoaded", async () => {
    try {
      await loadDemos();
    } catch (error) {
      Dex.reportError(error, "loading demos");
    }
    refresh();
  });
})();
