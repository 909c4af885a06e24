/* DexStudio dashboard — shared helpers for every page (no build step, no dependencies but
 * plotly.js served by our own server). A native ES module: pages and the studio
 * `import { Dex } from "/static/api.js"` (window.Dex too, for the console and tests).
 *
 * - Dex.api(): fetch wrapper for the REST API (session cookie; X-CSRF-Token on changes;
 *   errors become Dex.ApiError with the server's detail, naming the offending field).
 * - Dex.el(): DOM builder that only ever sets text (never innerHTML), so user-supplied
 *   names, tags and log lines cannot inject markup.
 * - Dex.plot(): Plotly.react with a shared look and `uirevision`, so redraws with new data
 *   keep the user's zoom and legend choices; it records every figure's traces in
 *   `window.__dexPlots[name]` (plain arrays) for browser tests.
 * - Metric and x-axis descriptions shared by the run and compare pages.
 * - Dex.runStream(): the one subscriber to a run's server-sent events (metric rows, status
 *   changes, the end), resuming after the last iteration a page already has.
 */
"use strict";

window.__dexPlots = window.__dexPlots || {};

const Dex = (() => {
  class ApiError extends Error {
    constructor(status, detail) {
      super(ApiError.describe(detail));
      this.status = status;
      this.detail = detail;
      /** Field paths named by a 422, e.g. [["config", "iterations"]]. */
      this.fields = Array.isArray(detail)
        ? detail.map((d) => (d.loc || []).filter((p) => p !== "body" && p !== "query"))
        : [];
    }

    static describe(detail) {
      if (Array.isArray(detail)) {
        return detail.map((d) => {
          const where = (d.loc || []).filter((p) => p !== "body" && p !== "query").join(".");
          return where ? `${where}: ${d.msg}` : d.msg;
        }).join("; ");
      }
      return typeof detail === "string" ? detail : JSON.stringify(detail);
    }
  }

  function cookie(name) {
    const prefix = `${name}=`;
    const hit = document.cookie.split("; ").find((c) => c.startsWith(prefix));
    return hit ? decodeURIComponent(hit.slice(prefix.length)) : "";
  }

  function loginUrl() {
    return `/login?next=${encodeURIComponent(location.pathname + location.search)}`;
  }

  /** Call the API. `json` sends a JSON body, `form` a FormData; `raw` returns the Response. */
  async function api(path, { method = "GET", json, form, raw = false, signal } = {}) {
    const headers = { Accept: "application/json" };
    let body;
    if (json !== undefined) {
      headers["Content-Type"] = "application/json";
      body = JSON.stringify(json);
    } else if (form !== undefined) {
      body = form;
    }
    if (!["GET", "HEAD"].includes(method)) headers["X-CSRF-Token"] = cookie("dex_csrf");
    const res = await fetch(path, { method, headers, body, credentials: "same-origin", signal });
    if (res.status === 401) {
      location.assign(loginUrl());
      throw new ApiError(401, "your session has ended; log in again");
    }
    if (!res.ok) {
      let detail = `${res.status} ${res.statusText}`;
      const text = await res.text();
      try {
        detail = JSON.parse(text).detail ?? detail;
      } catch (parseError) {
        // Not JSON (e.g. a proxy's error page): keep the status line and the text.
        detail = `${detail}${text ? `: ${text.slice(0, 200)}` : ""}`;
      }
      throw new ApiError(res.status, detail);
    }
    if (raw) return res;
    if (res.status === 204) return null;
    const type = res.headers.get("content-type") || "";
    return type.includes("json") ? res.json() : res.text();
  }

  /** Build an element: el("a", {href, class, onclick, dataset}, "text", child, [more]). */
  function el(tag, attrs = {}, ...children) {
    const node = document.createElement(tag);
    for (const [key, value] of Object.entries(attrs || {})) {
      if (value === undefined || value === null || value === false) continue;
      if (key === "class") node.className = value;
      else if (key === "dataset") Object.assign(node.dataset, value);
      else if (key.startsWith("on") && typeof value === "function") {
        node.addEventListener(key.slice(2), value);
      } else if (key === "value") node.value = value;
      else if (key === "checked" || key === "selected" || key === "disabled") node[key] = !!value;
      else node.setAttribute(key, value === true ? "" : String(value));
    }
    append(node, children);
    return node;
  }

  function append(node, children) {
    for (const child of children.flat(Infinity)) {
      if (child === undefined || child === null || child === false) continue;
      node.append(child instanceof Node ? child : document.createTextNode(String(child)));
    }
    return node;
  }

  function clear(node, ...children) {
    node.replaceChildren();
    return append(node, children);
  }

  function $(selector, root = document) {
    return root.querySelector(selector);
  }

  // ------------------------------------------------------------------ formatting
  function num(value, digits = 4) {
    if (value === null || value === undefined || Number.isNaN(value)) return "—";
    if (typeof value !== "number") return String(value);
    if (Number.isInteger(value)) return value.toLocaleString("en-US");
    const abs = Math.abs(value);
    if (abs >= 1000) return value.toLocaleString("en-US", { maximumFractionDigits: 1 });
    if (abs !== 0 && abs < 1e-3) return value.toExponential(2);
    return Number(value.toPrecision(digits)).toString();
  }

  function pct(value, digits = 0) {
    return value === null || value === undefined ? "—" : `${(100 * value).toFixed(digits)} %`;
  }

  function when(iso) {
    if (!iso) return "—";
    const date = new Date(iso);
    return Number.isNaN(date.getTime()) ? iso : date.toLocaleString("en-GB", {
      year: "numeric", month: "short", day: "2-digit", hour: "2-digit", minute: "2-digit",
    });
  }

  function duration(seconds) {
    if (seconds === null || seconds === undefined) return "—";
    if (seconds < 60) return `${seconds.toFixed(1)} s`;
    const m = Math.floor(seconds / 60);
    return m < 60 ? `${m} min ${Math.round(seconds % 60)} s` : `${Math.floor(m / 60)} h ${m % 60} min`;
  }

  function statusBadge(status) {
    return el("span", { class: `badge status-${status}`, title: `status: ${status}` }, status);
  }

  function progressBar(fraction, label) {
    const value = Math.max(0, Math.min(1, fraction || 0));
    return el("span", { class: "progress", title: label || pct(value) },
      el("span", { class: "progress-fill", style: `width:${(100 * value).toFixed(1)}%` }),
      el("span", { class: "progress-label" }, label || pct(value)));
  }

  /** Escape text for plotly labels (plotly renders a small HTML subset in names/titles). */
  function plotText(text) {
    return String(text).replace(/&/g, "&amp;").replace(/</g, "&lt;").replace(/>/g, "&gt;");
  }

  // ------------------------------------------------------------------ page plumbing
  function flash(message, kind = "info", { node = null, timeout = 8000 } = {}) {
    const box = $("#flash");
    if (!box) return;
    const item = el("div", { class: `flash flash-${kind}`, role: kind === "error" ? "alert" : "status" },
      node || message,
      el("button", { class: "flash-close", type: "button", "aria-label": "dismiss",
        onclick: () => item.remove() }, "×"));
    box.append(item);
    if (timeout && kind !== "error") setTimeout(() => item.remove(), timeout);
  }

  function reportError(error, context = "") {
    // Shown to the user; logged as a warning (handled errors are not page errors).
    console.warn(context, error);
    flash(`${context ? `${context}: ` : ""}${error.message || error}`, "error");
  }

  function query() {
    return new URLSearchParams(location.search);
  }

  /** Replace the URL's query (empty values dropped) without reloading. */
  function setQuery(values) {
    const params = new URLSearchParams();
    for (const [key, value] of Object.entries(values)) {
      if (value !== undefined && value !== null && value !== "") params.set(key, value);
    }
    const search = params.toString();
    history.replaceState(null, "", `${location.pathname}${search ? `?${search}` : ""}`);
  }

  /** Start a browser download of a same-origin GET URL (the session cookie authenticates). */
  function download(url) {
    const a = el("a", { href: url, download: "", class: "hidden" });
    document.body.append(a);
    a.click();
    a.remove();
  }

  function downloadText(filename, text, type = "text/csv") {
    const url = URL.createObjectURL(new Blob([text], { type }));
    const a = el("a", { href: url, download: filename, class: "hidden" });
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 10000);
  }

  async function whoAmI() {
    const slot = $("#who");
    if (!slot) return;
    try {
      const me = await api("/api/me");
      clear(slot, el("span", { class: "who-name", title: `signed in via ${me.via}` }, me.name),
        " ", el("span", { class: "badge" }, me.role), " ", el("a", { href: "/logout" }, "log out"));
    } catch (error) {
      reportError(error, "who am I");
    }
  }

  function markNav() {
    const page = document.body.dataset.nav;
    for (const link of document.querySelectorAll("nav.main-nav a")) {
      if (link.dataset.nav === page) link.setAttribute("aria-current", "page");
    }
  }

  // ------------------------------------------------------------------ plotting
  const COLORS = ["#1f6feb", "#d1242f", "#1a7f37", "#8250df", "#bf8700", "#0598bc", "#cf222e",
    "#57606a", "#e16f24", "#116329"];

  function color(i, alpha = 1) {
    const hex = COLORS[((i % COLORS.length) + COLORS.length) % COLORS.length];
    if (alpha >= 1) return hex;
    const [r, g, b] = [1, 3, 5].map((k) => parseInt(hex.slice(k, k + 2), 16));
    return `rgba(${r},${g},${b},${alpha})`;
  }

  function isObject(value) {
    return value && typeof value === "object" && !Array.isArray(value);
  }

  function merge(base, extra) {
    const out = { ...base };
    for (const [key, value] of Object.entries(extra || {})) {
      out[key] = isObject(value) && isObject(base[key]) ? merge(base[key], value) : value;
    }
    return out;
  }

  const BASE_LAYOUT = {
    margin: { l: 64, r: 24, t: 48, b: 56 },
    font: { family: "system-ui, -apple-system, Segoe UI, Roboto, sans-serif", size: 12, color: "#1f2328" },
    title: { x: 0.01, xanchor: "left", font: { size: 15 } },
    paper_bgcolor: "#ffffff",
    plot_bgcolor: "#ffffff",
    hovermode: "x unified",
    hoverlabel: { namelength: -1 },
    legend: { orientation: "h", x: 0, y: -0.22, yanchor: "top" },
    xaxis: { gridcolor: "#eaeef2", zeroline: false, automargin: true },
    yaxis: { gridcolor: "#eaeef2", zeroline: false, automargin: true },
  };
  const CONFIG = { responsive: true, displaylogo: false, modeBarButtonsToRemove: ["lasso2d", "select2d"] };

  function plainArray(values) {
    if (values === undefined || values === null) return undefined;
    if (Array.isArray(values)) return values.map((v) => (Array.isArray(v) ? plainArray(v) : v));
    if (ArrayBuffer.isView(values)) return Array.from(values);
    return values;
  }

  /**
   * Draw (or redraw in place) a figure. `layout.uirevision` defaults to the plot's name, so a
   * redraw with new data keeps the user's zoom, pan and legend toggles.
   */
  function plot(name, div, traces, layout = {}) {
    const full = merge(BASE_LAYOUT, { uirevision: name, ...layout });
    if (typeof full.title === "string") full.title = { ...BASE_LAYOUT.title, text: full.title };
    Plotly.react(div, traces, full, CONFIG);
    const points = traces.reduce((n, t) => n + (t.meta && t.meta.role === "band" ? 0 : (t.y || t.z || []).length), 0);
    div.dataset.plot = name;
    div.dataset.points = String(points);
    window.__dexPlots[name] = {
      title: full.title && full.title.text,
      xaxis: full.xaxis && full.xaxis.title && (full.xaxis.title.text ?? full.xaxis.title),
      yaxis: full.yaxis && full.yaxis.title && (full.yaxis.title.text ?? full.yaxis.title),
      traces: traces.map((t) => ({
        name: t.name, type: t.type || "scatter", mode: t.mode, fill: t.fill, meta: t.meta,
        x: plainArray(t.x), y: plainArray(t.y), z: plainArray(t.z),
      })),
    };
    return div;
  }

  /**
   * A group's curve as mean ± std over its seeds: a filled band (when n > 1) and the mean
   * line, sharing a legend group. `group`: {id, label, index}; `points`: [{x, y, std, n,
   * iteration}] (compare page and experiment report alike). `meta` adds to the mean's meta.
   */
  function bandTraces(group, points, n, yFmt = "%{y:.4g}", meta = {}) {
    const xs = points.map((p) => p.x);
    const out = [];
    if (n > 1 && points.length) {
      const upper = points.map((p) => p.y + (p.std || 0));
      const lower = points.map((p) => p.y - (p.std || 0));
      out.push({ name: `${plotText(group.label)} ± std`, uid: `band-${group.id}`, x: [...xs, ...xs.slice().reverse()],
        y: [...upper, ...lower.reverse()], fill: "toself", fillcolor: color(group.index, 0.16), line: { width: 0 },
        mode: "lines", hoverinfo: "skip", showlegend: false, legendgroup: group.id,
        meta: { role: "band", group: group.id, n } });
    }
    out.push({ name: `${plotText(group.label)} (N=${n})`, uid: `mean-${group.id}`, x: xs, y: points.map((p) => p.y),
      customdata: points.map((p) => [p.std, p.n, p.iteration]), mode: points.length < 40 ? "lines+markers" : "lines",
      line: { color: color(group.index), width: 2.5 }, marker: { size: 5 }, legendgroup: group.id,
      meta: { role: "mean", group: group.id, n, ...meta },
      hovertemplate: `${plotText(group.label)}: ${yFmt}${n > 1 ? " ± %{customdata[0]:.3g} (n=%{customdata[1]})" : ""} · iteration %{customdata[2]}<extra></extra>` });
    return out;
  }

  function emptyPlot(name, div, title, message) {
    return plot(name, div, [], {
      title, xaxis: { visible: false }, yaxis: { visible: false },
      annotations: [{ text: plotText(message), showarrow: false, xref: "paper", yref: "paper",
        x: 0.5, y: 0.5, font: { color: "#6e7781", size: 13 } }],
    });
  }

  // ------------------------------------------------------------------ metrics
  /** Per-iteration metric keys: label, unit (axis title) and how to show values. */
  const METRICS = {
    success_rate: { label: "Success rate (evaluation)", unit: "success rate", percent: true },
    train_success_rate: { label: "Success rate (training episodes)", unit: "success rate", percent: true },
    return_mean: { label: "True return (training episodes, mean)", unit: "return (task reward per episode)" },
    return_min: { label: "True return (training, min)", unit: "return (task reward per episode)" },
    return_max: { label: "True return (training, max)", unit: "return (task reward per episode)" },
    eval_return_mean: { label: "True return (evaluation)", unit: "return (task reward per episode)" },
    learned_reward_mean: { label: "Learned reward (mean per step)", unit: "learned reward per step" },
    learned_reward_std: { label: "Learned reward (std per step)", unit: "learned reward per step" },
    disc_loss: { label: "Discriminator loss", unit: "binary cross-entropy" },
    disc_accuracy: { label: "Discriminator accuracy", unit: "accuracy", percent: true },
    norm_mu: { label: "Reward normaliser μ", unit: "learned reward" },
    norm_sigma: { label: "Reward normaliser σ", unit: "learned reward" },
    entropy: { label: "Policy entropy", unit: "nats" },
    log_std_mean: { label: "Policy log σ (mean)", unit: "log std" },
    kl: { label: "KL(old ‖ new) per update", unit: "nats" },
    step_alpha: { label: "NPG step α", unit: "α" },
    demo_weight: { label: "DAPG demo weight", unit: "weight" },
    vf_loss: { label: "Value-function loss", unit: "MSE" },
    bc_loss: { label: "Behaviour-cloning loss", unit: "loss" },
  };

  const X_AXES = {
    iteration: { label: "Iteration", key: "iteration", hover: "iteration %{x}" },
    samples: { label: "Environment steps (samples)", key: "samples", hover: "%{x:,} steps" },
    wall_time_s: { label: "Wall time (s)", key: "wall_time_s", hover: "%{x:.1f} s" },
  };

  function metricLabel(key) {
    return (METRICS[key] && METRICS[key].label) || key;
  }

  function yAxisFor(key) {
    const m = METRICS[key] || { unit: key };
    return m.percent ? { title: { text: m.unit }, tickformat: ".0%", rangemode: "tozero" }
      : { title: { text: m.unit } };
  }

  function yHover(key) {
    return METRICS[key] && METRICS[key].percent ? "%{y:.1%}" : "%{y:.4g}";
  }

  /**
   * Follow a run live: `GET /api/runs/{id}/events?after=…` with `after()` the last iteration
   * the page holds (asked again on each connect). Calls onOpen(), onMetric(row),
   * onStatus(run), onEnd() when the run has reached a final status, and onBroken() when the
   * connection failed (the stream is closed then; the page decides whether to reconnect with
   * `stream.connect()`). Returns {connect, close, open}.
   */
  function runStream(runId, { after = () => -1, onOpen, onMetric, onStatus, onEnd, onBroken } = {}) {
    let source = null;
    const close = () => {
      if (source) source.close();
      source = null;
    };
    const connect = () => {
      close();
      const current = new EventSource(`/api/runs/${runId}/events?after=${after()}`);
      source = current;
      current.addEventListener("open", () => onOpen && onOpen());
      current.addEventListener("metric", (event) => onMetric && onMetric(JSON.parse(event.data)));
      current.addEventListener("status", (event) => onStatus && onStatus(JSON.parse(event.data)));
      current.addEventListener("end", () => {
        close();
        if (onEnd) onEnd();
      });
      current.addEventListener("error", () => {
        if (source !== current) return; // already closed on purpose
        close();
        if (onBroken) onBroken();
      });
    };
    connect();
    return { connect, close, get open() { return source !== null; } };
  }

  document.addEventListener("DOMContentLoaded", () => {
    markNav();
    whoAmI();
  });

  /** Fetch a video from the API and play it in `video` (muted, looping). Fetched as a blob
   * rather than set as the element's src, so that when there is no video the page shows the
   * server's reason (`status` gets "Video unavailable: …"); `video.dataset.state` becomes
   * "loaded" or "unavailable" (browser tests wait on it). Returns the Response or null. */
  async function loadVideo(video, status, path, rendering = "loading the video…") {
    video.dataset.state = "loading";
    video.classList.add("hidden");
    status.textContent = rendering;
    try {
      const res = await api(path, { raw: true });
      const blob = await res.blob();
      if (video.src.startsWith("blob:")) URL.revokeObjectURL(video.src);
      video.src = URL.createObjectURL(blob);
      video.classList.remove("hidden");
      status.textContent = "";
      video.dataset.state = "loaded";
      return res;
    } catch (error) {
      status.textContent = `Video unavailable: ${error.message}`;
      video.dataset.state = "unavailable";
      return null;
    }
  }

  /* An experiment's seeds as text: the experiment's, then the variants that have their own
   * (a fixed-reward variant's are its fresh policies', run on every source run). */
  function experimentSeeds(spec) {
    const own = (spec.variants || []).filter((v) => Array.isArray(v.seeds) && v.seeds.length);
    return [(spec.seeds || []).join(", "),
      ...own.map((v) => `${v.name}: ${v.seeds.join(", ")}`)].join("; ");
  }

  return {
    ApiError, api, el, experimentSeeds, append, clear, $, num, pct, when, duration, statusBadge, progressBar, loadVideo,
    plotText, flash, reportError, query, setQuery, download, downloadText, cookie, color,
    merge, plot, emptyPlot, bandTraces, runStream, METRICS, X_AXES, metricLabel, yAxisFor, yHover,
  };
})();

window.Dex = Dex;

export { Dex };
export default Dex;
