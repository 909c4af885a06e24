/* One run (/runs/{id}): live learning curves fed by the run's server-sent events, the
 * learned-reward heatmap over the xy plane around the target and the reward-vs-distance
 * curve (thesis fig. 6.1) for the latest or any checkpoint, the final policy's evaluation
 * video (or why there is none), configuration (differences from the algorithm's defaults
 * marked), logs, policy downloads, "watch in studio", cancel, the run's tags and notes
 * (editable; PATCH /api/runs/{id}), and for a finished AIRL/GAIL run "Train from scratch on
 * this learned reward" at a chosen checkpoint with chosen policy seeds (POST
 * /api/runs/{id}/fixed-reward, thesis 5.7); a fixed-reward run says which run's reward it
 * trains on and shows its Table 5.1 figure so far (GET /api/runs/{id}/fixed-reward).
 *
 * New metric rows redraw the figures with Plotly.react and a fixed uirevision: zoom, pan and
 * legend toggles survive live updates. `window.__dexLive` reports the event stream's state
 * for browser tests. */
import { Dex } from "/static/api.js";

(() => {
  const { api, el, clear, $, num, pct, when, duration, statusBadge, progressBar, plot, emptyPlot,
    color, plotText, flash, reportError, X_AXES, yHover } = Dex;
  const runId = parseInt(location.pathname.split("/").filter(Boolean).pop(), 10);
  const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);
  const LEARNED_REWARD_ALGOS = new Set(["airl", "gail", "gcl"]);
  const POLL_MS = 3000;

  let run = null;
  let rows = [];
  let defaults = {};
  let lastLogId = 0;
  let source = null;
  // GET /api/runs/{id}/fixed-reward: a source's checkpoints, a fixed-reward run's figures.
  let fixedInfo = null;
  const live = { connected: false, metricEvents: 0, statusEvents: 0, reconnects: 0, lastIteration: -1, status: null };
  window.__dexLive = live;

  // ------------------------------------------------------------------ curves
  const band = (upper, lower, name, i, legendgroup) => [
    { key: upper, role: "band", edge: "upper", name: `${name} (upper)`, legendgroup, color: i },
    { key: lower, role: "band", edge: "lower", name, legendgroup, color: i },
  ];
  const PLOTS = [
    { name: "success", div: "#plot-success", title: "Success rate", percent: true, yTitle: "success rate",
      series: [{ key: "success_rate", name: "evaluation (mean action)", color: 0 },
        { key: "train_success_rate", name: "training episodes", color: 1, dash: "dot" }] },
    { name: "return", div: "#plot-return", title: "True return (task reward per episode)", yTitle: "return",
      series: [...band("return_max", "return_min", "training min–max", 0, "train"),
        { key: "return_mean", name: "training mean", color: 0, legendgroup: "train" },
        { key: "eval_return_mean", name: "evaluation", color: 3 }] },
    { name: "learned-reward", learnedReward: true, div: "#plot-learned-reward", title: "Learned reward statistics (before normalisation)",
      yTitle: "learned reward per step", series: [{ key: "learned_reward_mean", name: "mean", color: 2 }],
      meanStd: { mean: "learned_reward_mean", std: "learned_reward_std", name: "± std over the batch", color: 2 } },
    { name: "discriminator", learnedReward: true, div: "#plot-discriminator", title: "Discriminator loss and accuracy", yTitle: "loss (binary cross-entropy)",
      y2: { title: "accuracy", percent: true },
      series: [{ key: "disc_loss", name: "loss", color: 1 }, { key: "disc_accuracy", name: "accuracy", color: 2, axis: "y2" }] },
    { name: "disc-classes", learnedReward: true, div: "#plot-disc-classes",
      title: "Discriminator by class, on each iteration's fresh samples", yTitle: "mean D", percent: true,
      y2: { title: "learned vs true reward (Pearson r)" },
      series: [{ key: "disc_expert_d", name: "mean D on demo transitions", color: 0 },
        { key: "disc_policy_d", name: "mean D on policy transitions", color: 1 },
        { key: "reward_true_corr", name: "learned vs true reward, r", color: 4, dash: "dot", axis: "y2" }] },
    { name: "normaliser", learnedReward: true, div: "#plot-normaliser", title: "Reward normalisation μ / σ (EMA, thesis eq. 4.6)", yTitle: "learned reward",
      series: [{ key: "norm_mu", name: "μ", color: 5 }, { key: "norm_sigma", name: "σ", color: 6, dash: "dot" }] },
    { name: "policy", div: "#plot-policy", title: "Policy entropy and KL", yTitle: "entropy (nats)", y2: { title: "KL per update (nats)" },
      series: [{ key: "entropy", name: "entropy", color: 7 }, { key: "kl", name: "KL(old ‖ new)", color: 8, axis: "y2" }] },
  ];

  function xKey() {
    return $("#run-xaxis").value;
  }

  function hasData(key) {
    return rows.some((r) => r[key] !== null && r[key] !== undefined);
  }

  function tracesFor(spec) {
    const xk = xKey();
    const xs = rows.map((r) => r[X_AXES[xk].key]);
    const traces = [];
    if (spec.meanStd && hasData(spec.meanStd.mean) && hasData(spec.meanStd.std)) {
      const { mean, std, name, color: c } = spec.meanStd;
      const upper = rows.map((r) => (r[mean] === null || r[std] === null ? null : r[mean] + r[std]));
      const lower = rows.map((r) => (r[mean] === null || r[std] === null ? null : r[mean] - r[std]));
      traces.push({ name: `${name} (upper)`, x: xs, y: upper, uid: `${spec.name}-upper`, mode: "lines", line: { width: 0, color: color(c) },
        showlegend: false, hoverinfo: "skip", meta: { key: std, role: "band", edge: "upper" } });
      traces.push({ name, x: xs, y: lower, uid: `${spec.name}-lower`, mode: "lines", line: { width: 0, color: color(c) },
        fill: "tonexty", fillcolor: color(c, 0.18), customdata: rows.map((r) => r[std]),
        hovertemplate: "std %{customdata:.4g}<extra></extra>", meta: { key: std, role: "band", edge: "lower" } });
    }
    for (const s of spec.series) {
      if (!hasData(s.key)) continue;
      const y = rows.map((r) => (r[s.key] === undefined ? null : r[s.key]));
      const percent = s.axis === "y2" ? spec.y2 && spec.y2.percent : spec.percent;
      const trace = { name: plotText(s.name), x: xs, y, uid: `${spec.name}-${s.key}`, mode: rows.length < 40 ? "lines+markers" : "lines",
        line: { color: color(s.color), dash: s.dash || "solid", width: 2 }, marker: { size: 5 },
        meta: { key: s.key, role: s.role || "line", edge: s.edge },
        customdata: rows.map((r) => r.iteration),
        hovertemplate: `${plotText(s.name)}: ${percent ? "%{y:.1%}" : yHover(s.key)} (iteration %{customdata})<extra></extra>` };
      if (s.axis) trace.yaxis = s.axis;
      if (s.legendgroup) trace.legendgroup = s.legendgroup;
      if (s.edge === "upper") {
        Object.assign(trace, { mode: "lines", line: { width: 0, color: color(s.color) }, showlegend: false, hoverinfo: "skip" });
        delete trace.hovertemplate;
      } else if (s.edge === "lower") {
        Object.assign(trace, { mode: "lines", line: { width: 0, color: color(s.color) }, fill: "tonexty",
          fillcolor: color(s.color, 0.15), hovertemplate: `training min: %{y:.4g}<extra></extra>` });
      }
      traces.push(trace);
    }
    return traces;
  }

  function drawCurves() {
    const xk = xKey();
    for (const spec of PLOTS) {
      const div = $(spec.div);
      const panel = div.closest(".panel");
      if (spec.learnedReward && !LEARNED_REWARD_ALGOS.has(run.algo)) {
        panel.classList.add("hidden"); // this algorithm has no discriminator or learned reward
        continue;
      }
      const traces = tracesFor(spec);
      if (!traces.length) {
        const why = rows.length ? `not reported by ${run.algo}` : (TERMINAL.has(run.status) ? "no iterations recorded" : "waiting for the first iteration…");
        emptyPlot(spec.name, div, spec.title, why);
        continue;
      }
      const layout = {
        title: spec.title, uirevision: `${spec.name}:${xk}`,
        xaxis: { title: { text: X_AXES[xk].label } },
        yaxis: spec.percent ? { title: { text: spec.yTitle }, tickformat: ".0%", range: [-0.02, 1.02] } : { title: { text: spec.yTitle } },
      };
      if (xk === "iteration" && rows.length && rows[rows.length - 1].iteration <= 12) layout.xaxis.dtick = 1;
      if (spec.y2) {
        layout.margin = { r: 72 };
        layout.yaxis2 = { title: { text: spec.y2.title }, overlaying: "y", side: "right", showgrid: false, automargin: true };
        if (spec.y2.percent) Object.assign(layout.yaxis2, { tickformat: ".0%", range: [-0.02, 1.02] });
      }
      plot(spec.name, div, traces, layout);
    }
  }

  let drawPending = false;
  function scheduleDraw() {
    if (drawPending) return;
    drawPending = true;
    setTimeout(() => { drawPending = false; drawCurves(); }, 60);
  }

  function addRow(row) {
    const last = rows.length ? rows[rows.length - 1].iteration : -1;
    if (row.iteration <= last) rows = rows.filter((r) => r.iteration < row.iteration); // resumed from a checkpoint
    rows.push(row);
    live.lastIteration = row.iteration;
    scheduleDraw();
  }

  // ------------------------------------------------------------------ header
  function item(label, value) {
    return el("div", { class: "item" }, el("span", { class: "label" }, label), el("span", { class: "value" }, value));
  }

  function policyLinks() {
    const links = [];
    const kinds = run.status === "succeeded" ? ["final", "best"] : [];
    if (run.checkpoint_iteration >= 0) kinds.push("latest");
    for (const which of kinds) {
      for (const [format, label] of [["state_dict", "state dict"], ["torchscript", "TorchScript"]]) {
        links.push(el("a", { class: "button policy-download", download: "", dataset: { which, format },
          href: `/api/runs/${runId}/policy?format=${format}&which=${which}` }, `${which} policy (${label})`));
      }
    }
    return links.length ? links : [el("span", { class: "muted" }, "no policy yet (one appears at the first checkpoint)")];
  }

  function renderHead() {
    document.title = `Run #${run.id} · DexStudio`;
    $("#crumb").textContent = `#${run.id}`;
    clear($("#run-title"), `Run #${run.id}: ${run.name || run.preset || run.algo} on ${run.task} `, statusBadge(run.status));
    const elapsed = rows.length ? rows[rows.length - 1].wall_time_s : null;
    const active = !TERMINAL.has(run.status);
    clear($("#run-head"),
      item("Progress", progressBar(run.progress, `${Math.max(0, run.iteration)} / ${run.iterations} iterations`)),
      item("Algorithm", `${run.algo}${run.preset ? ` (preset ${run.preset})` : ""}`),
      item("Seed", String(run.seed)),
      item("Group", el("a", { href: `/compare?groups=${encodeURIComponent(run.group_id)}`, title: "compare the seeds of this group" }, run.group_id)),
      item("Best success", pct(run.best_success)), item("Last success", pct(run.last_success)),
      item("Training time", duration(elapsed)), item("Attempts", String(run.attempts)),
      item("Created", when(run.created_at)), item("Finished", when(run.finished_at)),
      run.error ? item("Error", el("span", { class: "bad" }, run.error)) : null,
      run.experiment_id !== null ? item("Experiment", el("a", { href: `/experiments/${run.experiment_id}` }, `#${run.experiment_id} · ${run.variant}`)) : null,
      run.reward_of ? item("Trained on the reward of", el("span", { id: "reward-of" },
        el("a", { href: `/runs/${run.reward_of.run_id}` }, `run #${run.reward_of.run_id}`),
        run.reward_of.reward ? `: ${run.reward_of.reward}` : ` (${run.reward_of.iteration === null ? "its last" : `iteration ${run.reward_of.iteration}`} checkpoint, resolved when the run starts)`)) : null,
      run.reward_of && fixedInfo ? item("Table 5.1 figure", el("span", { id: "table-5-1", title: "thesis Table 5.1: the mean over the iterations of each batch's best true episode return; beside it the best per-iteration mean true return" },
        fixedInfo.figure === null ? "— (no iteration yet)"
          : `${num(fixedInfo.figure)} over ${fixedInfo.iterations} iterations (best mean return ${num(fixedInfo.best_mean_return)})`)) : null,
      el("div", { class: "toolbar" },
        el("a", { class: "button", href: `/studio?run=${run.id}` }, "▶ Watch in studio"),
        active ? el("button", { type: "button", class: "danger", id: "cancel-run", onclick: cancel }, run.cancel_requested ? "Cancelling…" : "Cancel run") : null,
        fixedRewardControls(),
        policyLinks()));
    live.status = run.status;
  }

  // ------------------------------------------------------------------ tags and notes
  function renderInfo() {
    $("#run-tags").value = run.tags.join(", ");
    $("#run-notes").value = run.notes;
  }

  async function saveInfo(event) {
    event.preventDefault();
    const tags = $("#run-tags").value.split(",").map((t) => t.trim()).filter(Boolean);
    try {
      run = await api(`/api/runs/${runId}`, { method: "PATCH", json: { tags, notes: $("#run-notes").value } });
      renderInfo();
      flash("Tags and notes saved.", "ok");
    } catch (error) {
      reportError(error, "tags and notes");
    }
  }

  async function cancel() {
    try {
      run = await api(`/api/runs/${runId}/cancel`, { method: "POST" });
      renderHead();
      flash("Cancel requested: the run stops at its next iteration and keeps its metrics.", "ok");
    } catch (error) {
      reportError(error, "cancel");
    }
  }

  /* A finished AIRL/GAIL run: which checkpoint's reward, which fresh-policy seeds (one NPG
   * run each: Table 5.1's figure rests on a batch's luckiest episode), and the button. */
  function fixedRewardControls() {
    const iterations = fixedInfo ? fixedInfo.reward_iterations : [];
    if (!LEARNED_REWARD_ALGOS.has(run.algo) || !TERMINAL.has(run.status) || !iterations.length) return null;
    const last = iterations[iterations.length - 1];
    return el("span", { class: "fixed-reward" },
      el("label", {}, "checkpoint ", el("select", { id: "fixed-reward-iteration", title: "the iteration whose learned reward the fresh policy trains on" },
        [...iterations].reverse().map((it) => el("option", { value: String(it) }, it === last ? `${it} (last)` : String(it))))),
      el("label", {}, " policy seeds ", el("input", { type: "text", id: "fixed-reward-seeds", value: String(run.seed), size: 8, title: "comma-separated whole numbers: one NPG run per seed" })),
      " ",
      el("button", { type: "button", id: "fixed-reward-run", onclick: fixedReward,
        title: "thesis 5.7 / Table 5.1: NPG from scratch for 10 iterations on this run's frozen learned reward at the chosen checkpoint; its curves show the true return" },
      "Train from scratch on this learned reward"));
  }

  // Status events come with every heartbeat: fetch again only for a new iteration or
  // status, and keep the answer of the latest request only.
  let fixedAsked = null;
  let fixedSeq = 0;
  async function loadFixedReward() {
    if (!LEARNED_REWARD_ALGOS.has(run.algo) && !run.reward_of) return;
    const key = `${run.iteration}|${run.status}`;
    if (key === fixedAsked) return;
    fixedAsked = key;
    const seq = ++fixedSeq;
    try {
      const info = await api(`/api/runs/${runId}/fixed-reward`);
      if (seq === fixedSeq) fixedInfo = info;
    } catch (error) {
      fixedAsked = null;  // try again on the next event
      reportError(error, "Table 5.1 figures");
    }
  }

  async function fixedReward() {
    const button = $("#fixed-reward-run");
    const text = $("#fixed-reward-seeds").value;
    const seeds = text.split(",").map((s) => s.trim()).filter(Boolean).map(Number);
    if (!seeds.length || seeds.some((s) => !Number.isInteger(s) || s < 0)) {
      flash(`Policy seeds must be comma-separated whole numbers, got "${text}".`, "error");
      return;
    }
    const chosen = parseInt($("#fixed-reward-iteration").value, 10);
    const iterations = fixedInfo.reward_iterations;
    // The last checkpoint of a succeeded run is "its last" (null), as from the CLI.
    const iteration = chosen === iterations[iterations.length - 1] && run.status === "succeeded" ? null : chosen;
    button.disabled = true;
    try {
      const launched = await api(`/api/runs/${runId}/fixed-reward`, { method: "POST", json: { iterations: 10, seeds, iteration } });
      location.assign(`/runs/${launched.runs[0].id}`);
    } catch (error) {
      button.disabled = false;
      reportError(error, "fixed-reward run");
    }
  }

  // ------------------------------------------------------------------ config and logs
  function renderConfig() {
    const show = (v) => (v === null || v === undefined ? "—" : typeof v === "object" ? JSON.stringify(v) : String(v));
    const rowsOut = [
      ["algorithm", run.algo], ["task", run.task], ["preset", run.preset], ["seed", run.seed],
      ["demos", `${run.demo_selector || "—"} → ${run.demo_ids.length} demo(s)`],
      ["task overrides", Object.keys(run.task_overrides).length ? run.task_overrides : "none"],
      ["backend", run.backend], ["owner", run.owner || "—"],
    ].map(([k, v]) => el("tr", {}, el("th", {}, k), el("td", {}, show(v))));
    const config = Object.keys(run.config).sort().map((key) => {
      const differs = key in defaults && JSON.stringify(defaults[key]) !== JSON.stringify(run.config[key]);
      return el("tr", {}, el("th", {}, el("code", {}, key)),
        el("td", { class: differs ? "diff" : "", title: key in defaults ? `default ${show(defaults[key])}` : "" }, show(run.config[key])));
    });
    clear($("#run-config"), el("tbody", {}, rowsOut, el("tr", {}, el("th", { colspan: 2 }, "configuration (highlighted: differs from the default)")), config));
    renderDataset();
  }

  /** A run on a dataset (selector dataset:NAME@VERSION) shows which version and its hash. */
  async function renderDataset() {
    const match = /(?:^|\+)dataset:([^@+\s]+)@(\d+)/.exec(run.demo_selector || "");
    if (!match) return;
    try {
      const d = await api(`/api/datasets/${encodeURIComponent(match[1])}/${match[2]}`);
      const body = $("#run-config tbody");
      body.insertBefore(el("tr", { id: "run-dataset" }, el("th", {}, "dataset"),
        el("td", {}, [el("code", {}, d.reference), ` · ${d.demos} demos · sha256 `,
          el("code", { title: d.content_hash }, d.content_hash.slice(0, 16)), "…"])), body.children[5] || null);
    } catch (error) {
      reportError(error, "loading the run's dataset");
    }
  }

  async function loadLogs() {
    try {
      const lines = await api(`/api/runs/${runId}/logs?after=${lastLogId}`);
      const box = $("#run-logs");
      const atBottom = box.scrollTop + box.clientHeight >= box.scrollHeight - 4;
      for (const line of lines) {
        lastLogId = Math.max(lastLogId, line.id);
        const time = new Date(line.ts * 1000).toLocaleTimeString();
        box.append(el("span", { class: line.level }, `${time} ${line.level.toUpperCase()} ${line.message}\n`));
      }
      const placeholder = box.querySelector(".placeholder");
      if (lines.length && placeholder) placeholder.remove();
      if (!box.childNodes.length) box.append(el("span", { class: "placeholder" }, "no log lines yet"));
      if (atBottom) box.scrollTop = box.scrollHeight;
    } catch (error) {
      reportError(error, "loading logs");
    }
  }

  // ------------------------------------------------------------------ reward maps
  /** Normalise the reward-map JSON: {xy: {x, y, values, target?}, curve: {distance, mean, std, min, max}}. */
  function parseRewardMap(body) {
    const xy = body.xy || body.heatmap || body.reward_map_xy || (body.values ? body : null);
    const curve = body.vs_distance || body.reward_vs_distance || body.distance_curve || body.curve
      || (Array.isArray(body.distance) ? body : null);
    return { xy, curve };
  }

  let mapIterations = [];
  let mapShown = null;

  function circle(r, label) {
    return { type: "circle", xref: "x", yref: "y", x0: -r, x1: r, y0: -r, y1: r,
      line: { color: "rgba(255,255,255,0.9)", width: 1.5, dash: "dot" }, name: label };
  }

  function drawRewardMap(body) {
    const { xy, curve } = parseRewardMap(body);
    const it = body.iteration;
    const holds = body.hold_object ?? (xy && xy.hold_object);
    $("#reward-map-info").textContent = [`iteration ${it}`, body.source, holds === undefined ? null : (holds ? "palm moves with the object" : "palm stays put")]
      .filter(Boolean).join(" · ");
    if (xy) {
      plot("reward-heatmap", $("#plot-reward-heatmap"), [
        { type: "heatmap", name: "learned reward", x: xy.x, y: xy.y, z: xy.values, colorscale: "Viridis",
          colorbar: { title: { text: "learned reward", side: "right" } },
          hovertemplate: "object − target: Δx %{x:.3f} m, Δy %{y:.3f} m<br>learned reward %{z:.4g}<extra></extra>" },
        { type: "scatter", mode: "markers", name: "target", x: [0], y: [0], marker: { symbol: "x", size: 12, color: "#ff4d4f" },
          hovertemplate: "target<extra></extra>", showlegend: false },
      ], {
        title: `Learned reward over object positions, xy plane at the target height (iteration ${it})`,
        hovermode: "closest", uirevision: "reward-heatmap",
        xaxis: { title: { text: "object x − target x (m)" }, constrain: "domain" },
        yaxis: { title: { text: "object y − target y (m)" }, scaleanchor: "x", constrain: "domain" },
        shapes: [circle(0.05), circle(0.1)],
        annotations: [{ x: 0.1, y: 0, text: "0.1 m", showarrow: false, xanchor: "left", font: { color: "#fff", size: 10 } }],
      });
    } else {
      emptyPlot("reward-heatmap", $("#plot-reward-heatmap"), "Learned reward heatmap", "this reward map has no xy grid");
    }
    if (curve) {
      const d = curve.distance;
      const traces = [];
      if (curve.std) {
        const upper = curve.mean.map((m, i) => m + curve.std[i]);
        const lower = curve.mean.map((m, i) => m - curve.std[i]);
        traces.push({ name: "mean + std", x: d, y: upper, mode: "lines", line: { width: 0, color: color(0) }, showlegend: false, hoverinfo: "skip", meta: { role: "band" } });
        traces.push({ name: "± std over directions", x: d, y: lower, mode: "lines", line: { width: 0, color: color(0) }, fill: "tonexty",
          fillcolor: color(0, 0.18), hoverinfo: "skip", meta: { role: "band" } });
      }
      if (curve.min && curve.max) {
        traces.push({ name: "min / max", x: d, y: curve.min, mode: "lines", line: { dash: "dot", width: 1, color: "#8c959f" }, legendgroup: "mm",
          hovertemplate: "min %{y:.4g}<extra></extra>" });
        traces.push({ name: "max", x: d, y: curve.max, mode: "lines", line: { dash: "dot", width: 1, color: "#8c959f" }, legendgroup: "mm", showlegend: false,
          hovertemplate: "max %{y:.4g}<extra></extra>" });
      }
      traces.push({ name: "mean over directions", x: d, y: curve.mean, mode: "lines", line: { color: color(0), width: 2.5 }, meta: { role: "mean" },
        hovertemplate: "distance %{x:.3f} m<br>learned reward %{y:.4g}<extra></extra>" });
      const vline = (x) => ({ type: "line", xref: "x", yref: "paper", x0: x, x1: x, y0: 0, y1: 1, line: { dash: "dash", color: "#bf8700", width: 1 } });
      plot("reward-distance", $("#plot-reward-distance"), traces, {
        title: `Learned reward vs object–target distance (iteration ${it}; cf. thesis fig. 6.1)`,
        uirevision: "reward-distance",
        xaxis: { title: { text: "object–target distance (m)" }, rangemode: "tozero" },
        yaxis: { title: { text: "learned reward" } },
        shapes: [vline(0.05), vline(0.1)],
        annotations: [{ x: 1, xref: "paper", y: 1, yref: "paper", yanchor: "bottom", xanchor: "right", showarrow: false,
          text: "dashed: the true reward's bonus radii, 0.05 m (+20) and 0.1 m (+10)", font: { size: 10, color: "#9a6700" } }],
      });
    } else {
      emptyPlot("reward-distance", $("#plot-reward-distance"), "Learned reward vs distance", "this reward map has no distance curve");
    }
  }

  function fillMapSelect(iterations) {
    const select = $("#reward-map-iteration");
    const current = select.value;
    clear(select, el("option", { value: "latest" }, "latest"),
      [...iterations].reverse().map((i) => el("option", { value: String(i) }, `iteration ${i}`)));
    select.value = [...select.options].some((o) => o.value === current) ? current : "latest";
  }

  function rewardMapReason() {
    if (!run.reward_maps) return `Reward maps are drawn for AIRL runs on relocate (the learned state reward g(s) over object positions around the target); this run is ${run.algo} on ${run.task}.`;
    return "No reward map yet: one is written at every checkpoint.";
  }

  function noRewardMap(why) {
    $("#reward-map-info").textContent = why;
    // Runs that can never have a map get a one-line note instead of two empty figures.
    $("#reward-map-panel .grid-2").classList.toggle("hidden", !hasRewardMaps());
    $("#reward-map-iteration").closest("label").classList.toggle("hidden", !hasRewardMaps());
    if (mapShown !== "none") {
      mapShown = "none";
      emptyPlot("reward-heatmap", $("#plot-reward-heatmap"), "Learned reward over the xy plane around the target", why);
      emptyPlot("reward-distance", $("#plot-reward-distance"), "Learned reward vs object–target distance", why);
    }
  }

  function hasRewardMaps() {
    return run.reward_maps; // the server's rule (backend.learn.reward_maps)
  }

  async function loadRewardMap() {
    if (!hasRewardMaps()) {
      noRewardMap(rewardMapReason());
      return;
    }
    const select = $("#reward-map-iteration");
    const wanted = select.value === "latest" ? null : select.value;
    try {
      const body = await api(`/api/runs/${runId}/reward-map${wanted ? `?iteration=${wanted}` : ""}`);
      const key = `${body.iteration}`;
      if (JSON.stringify(body.iterations) !== JSON.stringify(mapIterations)) {
        mapIterations = body.iterations || [];
        fillMapSelect(mapIterations);
      }
      if (key !== mapShown) {
        mapShown = key;
        drawRewardMap(body);
      }
    } catch (error) {
      if (error.status !== 404) {
        reportError(error, "loading the reward map");
        return;
      }
      noRewardMap(rewardMapReason());
    }
  }

  // ------------------------------------------------------------------ reward along demos
  let demosShown = null;

  /** g(s) over each training demo's steps: successful demos green, failed red, group means bold. */
  function drawRewardDemos(body) {
    const traces = [];
    const groupColour = { true: "#1a7f37", false: "#cf222e", null: "#8c959f" };
    for (const d of body.demos) {
      const label = d.success === null ? "unknown outcome" : (d.success ? "successful" : "failed");
      traces.push({ name: `demo ${d.demo_id ?? d.index} (${label})`, x: d.steps, y: d.reward, mode: "lines",
        line: { width: 1, color: groupColour[d.success] }, opacity: 0.45, legendgroup: label, showlegend: false,
        meta: { role: "demo", success: d.success, demo_id: d.demo_id },
        hovertemplate: `demo ${d.demo_id ?? d.index} (${label})<br>step %{x}: g %{y:.4g}<extra></extra>` });
    }
    for (const [name, g] of Object.entries(body.groups || {})) {
      if (!g.mean) continue;
      const longest = Math.max(...body.demos.map((d) => d.steps[d.steps.length - 1] || 0));
      traces.push({ name: `${name} demos: mean over the episode (N=${g.count})`, x: g.progress.map((p) => p * longest), y: g.mean,
        mode: "lines", line: { width: 3, color: name === "successful" ? "#1a7f37" : "#cf222e" }, meta: { role: "mean", group: name },
        hovertemplate: `${name}: %{y:.4g} at %{x:.0f} (fraction of each episode)<extra></extra>` });
    }
    const counts = Object.entries(body.groups || {}).map(([k, g]) => `${g.count} ${k}`).join(", ");
    $("#reward-demos-info").textContent = `iteration ${body.iteration} · ${body.source} · ${counts}. A reward the generator can follow rises `
      + "towards the goal on the successful demos and pays the failed ones less.";
    plot("reward-demos", $("#plot-reward-demos"), traces, {
      title: `Learned reward g(s) along the training demos (iteration ${body.iteration})`, hovermode: "closest",
      xaxis: { title: { text: "step of the demo (means: the same fraction of each episode)" } },
      yaxis: { title: { text: "learned reward g(s)" } },
    });
  }

  async function loadRewardDemos() {
    const panel = $("#reward-demos-panel");
    if (run.algo !== "airl" && run.algo !== "gcl") {
      panel.classList.add("hidden"); // a state reward: AIRL's g(s), GCL's −c(s)
      return;
    }
    try {
      const body = await api(`/api/runs/${runId}/reward-demos`);
      if (`${body.iteration}` !== demosShown) {
        demosShown = `${body.iteration}`;
        drawRewardDemos(body);
      }
    } catch (error) {
      if (error.status !== 404) {
        reportError(error, "loading the reward along the demos");
        return;
      }
      if (demosShown === null) {
        demosShown = "none";
        emptyPlot("reward-demos", $("#plot-reward-demos"), "Learned reward g(s) along the training demos",
          "none yet: it is written at every checkpoint");
      }
    }
  }

  // ------------------------------------------------------------------ live stream
  function lastIteration() {
    return rows.length ? rows[rows.length - 1].iteration : -1;
  }

  function connect() {
    if (source) source.close();
    $("#live-state").textContent = "live: connecting…";
    source = Dex.runStream(runId, {
      after: lastIteration,
      onOpen: () => {
        live.connected = true;
        $("#live-state").textContent = "● live";
      },
      onMetric: (row) => {
        live.metricEvents += 1;
        addRow(row);
      },
      onStatus: (fresh) => {
        live.statusEvents += 1;
        run = fresh;
        renderHead();
        // A fixed-reward run's figure grows with its iterations.
        if (run.reward_of) loadFixedReward().then(renderHead);
      },
      onEnd: () => {
        source = null;
        live.connected = false;
        $("#live-state").textContent = `finished (${run.status})`;
        finalRefresh();
      },
      onBroken: () => {
        source = null;
        live.connected = false;
        live.reconnects += 1;
        $("#live-state").textContent = "live: reconnecting…";
        // Re-check the run (and the session: api() redirects to the login on a 401), then resume.
        api(`/api/runs/${runId}`).then((fresh) => {
          run = fresh;
          renderHead();
          if (TERMINAL.has(run.status)) finalRefresh();
          else setTimeout(connect, 1500);
        }, (error) => { reportError(error, "live updates"); setTimeout(connect, 5000); });
      },
    });
  }

  // ------------------------------------------------------------------ evaluation video
  let videoShown = false;
  /** The final policy's evaluation episodes, rendered by the worker when the run finished;
   * otherwise the reason there is none (not finished, failed, rendering failed and why). */
  async function loadRunVideo() {
    if (videoShown) return;
    const status = $("#run-video-status");
    try {
      const info = await api(`/api/runs/${runId}/video/info`);
      if (!info.available) {
        status.textContent = `Video unavailable: ${info.reason}`;
        $("#run-video").dataset.state = "unavailable";
        return;
      }
      videoShown = true;
      const res = await Dex.loadVideo($("#run-video"), status, info.url);
      if (res) {
        const wins = info.successes.filter(Boolean).length;
        status.textContent = `${info.episodes} evaluation episode(s) of the final policy (iteration ${info.iteration}, mean action): ` +
          `${wins} successful; returns ${info.returns.map((r) => r.toFixed(0)).join(", ")}`;
      }
    } catch (error) {
      reportError(error, "loading the video");
    }
  }

  async function finalRefresh() {
    try {
      const fresh = await api(`/api/runs/${runId}/metrics?after=${lastIteration()}`);
      for (const row of fresh.metrics) addRow(row);
    } catch (error) {
      reportError(error, "loading the last metrics");
    }
    drawCurves();
    loadLogs();
    loadRewardMap();
    loadRewardDemos();
    loadRunVideo();
    // The finished run's figure, or (AIRL/GAIL) its checkpoints to train a fresh policy on.
    await loadFixedReward();
    renderHead();
  }

  function poll() {
    if (TERMINAL.has(run.status)) return;
    loadLogs();
    if (hasRewardMaps()) loadRewardMap();
    if (run.algo === "airl" || run.algo === "gcl") loadRewardDemos();
    setTimeout(poll, POLL_MS);
  }

  document.addEventListener("DOMContentLoaded", async () => {
    const q = Dex.query();
    if (q.get("x") && X_AXES[q.get("x")]) $("#run-xaxis").value = q.get("x");
    $("#run-xaxis").addEventListener("change", () => { Dex.setQuery({ x: xKey() === "iteration" ? "" : xKey() }); drawCurves(); });
    $("#reward-map-iteration").addEventListener("change", () => { mapShown = null; loadRewardMap(); });
    try {
      const [record, metrics, catalogue] = await Promise.all([
        api(`/api/runs/${runId}`), api(`/api/runs/${runId}/metrics`), api("/api/algorithms")]);
      run = record;
      const info = catalogue.algorithms.find((a) => a.algo === run.algo);
      defaults = info ? Object.fromEntries(Object.entries(info.config_schema.properties).map(([k, p]) => [k, p.default])) : {};
      for (const row of metrics.metrics) addRow(row);
    } catch (error) {
      reportError(error, `loading run ${runId}`);
      return;
    }
    await loadFixedReward();
    renderHead();
    renderInfo();
    $("#run-info").addEventListener("submit", saveInfo);
    renderConfig();
    drawCurves();
    await Promise.all([loadLogs(), loadRewardMap(), loadRewardDemos(), loadRunVideo()]);
    if (TERMINAL.has(run.status)) {
      $("#live-state").textContent = `finished (${run.status})`;
    } else {
      connect();
      setTimeout(poll, POLL_MS);
    }
    document.body.dataset.ready = "1";
  });
})();
