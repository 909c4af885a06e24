/* Runs page: the runs table (filters in the URL, refreshed while runs are active, select →
 * compare) and the launch form, generated from GET /api/algorithms: presets, every config
 * field of the chosen algorithm with its default, description and range, the demo
 * selector (with a live count of the demos it selects), seeds, and the task settings from
 * TaskConfig's schema (GET /api/settings). */
import { Dex } from "/static/api.js";

(() => {
  const { api, el, clear, $, pct, when, statusBadge, progressBar, flash, reportError } = Dex;
  const REFRESH_MS = 3000;
  let catalogue = null;
  let settings = null; // GET /api/settings: the task settings' schema and each task's defaults
  const selected = new Set();

  // ================================================================== runs table
  const filterForm = () => $("#run-filters");

  function runRow(run) {
    const check = el("input", { type: "checkbox", "aria-label": `select run ${run.id}`, checked: selected.has(run.id),
      onchange: (e) => { e.target.checked ? selected.add(run.id) : selected.delete(run.id); updateCompareButton(); } });
    const active = run.status === "queued" || run.status === "running";
    return el("tr", { dataset: { runId: run.id, status: run.status } },
      el("td", {}, check),
      el("td", {}, el("a", { href: `/runs/${run.id}` }, `#${run.id}`)),
      el("td", {}, run.name || "—", run.tags.map((tag) => el("button", { type: "button", class: "tag",
        title: `show the runs tagged ${tag}`, onclick: () => { filterForm().elements.tag.value = tag; loadRuns(); } }, tag))),
      el("td", {}, statusBadge(run.status), run.error ? el("span", { class: "bad", title: run.error }, " ⚠") : null),
      el("td", {}, run.algo), el("td", {}, run.task), el("td", {}, run.preset || "—"),
      el("td", { class: "num" }, run.seed),
      el("td", {}, el("a", { href: `/compare?groups=${encodeURIComponent(run.group_id)}`, title: "compare the seeds of this group" }, run.group_id)),
      el("td", { class: "num" }, pct(run.best_success)),
      el("td", {}, progressBar(run.progress, `${Math.max(0, run.iteration)} / ${run.iterations}`)),
      el("td", {}, when(run.created_at)),
      el("td", {}, active ? el("button", { type: "button", class: "secondary", onclick: () => cancel(run) }, "Cancel") : null));
  }

  async function cancel(run) {
    try {
      await api(`/api/runs/${run.id}/cancel`, { method: "POST" });
      flash(`Cancel requested for run #${run.id}.`, "ok");
      loadRuns();
    } catch (error) {
      reportError(error, `cancelling run ${run.id}`);
    }
  }

  function updateCompareButton() {
    const button = $("#compare-selected");
    button.disabled = selected.size === 0;
    button.textContent = selected.size ? `Compare ${selected.size} selected` : "Compare selected";
  }

  let refreshTimer = null;
  async function loadRuns() {
    clearTimeout(refreshTimer);
    const f = filterForm().elements;
    const params = { status: f.status.value, algo: f.algo.value, task: f.task.value,
      tag: f.tag.value.trim(), q: f.q.value.trim() };
    Dex.setQuery(params);
    const query = new URLSearchParams(Object.fromEntries(Object.entries(params).filter(([, v]) => v)));
    query.set("limit", "200");
    try {
      const list = await api(`/api/runs?${query}`);
      const head = el("thead", {}, el("tr", {}, ["", "Run", "Name", "Status", "Algorithm", "Task", "Preset", "Seed",
        "Group", "Best success", "Progress", "Created", ""].map((h) => el("th", {}, h))));
      const body = el("tbody", {}, list.runs.length ? list.runs.map(runRow)
        : el("tr", {}, el("td", { class: "empty", colspan: 13 }, "No runs match. Launch one below.")));
      clear($("#runs-table"), head, body);
      $("#runs-table").dataset.count = String(list.count);
      $("#runs-updated").textContent = `updated ${new Date().toLocaleTimeString()}`;
    } catch (error) {
      reportError(error, "loading runs");
    }
    refreshTimer = setTimeout(loadRuns, REFRESH_MS);
  }

  // ================================================================== launch form
  const form = () => $("#launch-form");
  let fieldValues = {}; // name → value the user typed (kept across algorithm switches)

  function algoInfo(algo) {
    return catalogue.algorithms.find((a) => a.algo === algo);
  }

  function presetInfo(name) {
    return catalogue.presets.find((p) => p.name === name);
  }

  function isNullable(prop) {
    return Array.isArray(prop.type) && prop.type.includes("null");
  }

  function baseType(prop) {
    return Array.isArray(prop.type) ? prop.type.find((t) => t !== "null") : prop.type;
  }

  function rangeText(prop) {
    const lo = prop.minimum ?? (prop.items && prop.items.minimum);
    const hi = prop.maximum ?? (prop.items && prop.items.maximum);
    const parts = [];
    if (lo !== undefined || hi !== undefined) parts.push(`range [${lo ?? "−∞"}, ${hi ?? "∞"}]`);
    if (prop.enum) parts.push(`one of ${prop.enum.join(", ")}`);
    parts.push(`default ${JSON.stringify(prop.default)}`);
    return parts.join(" · ");
  }

  function inputFor(name, prop, value) {
    const type = baseType(prop);
    const id = `cfg-${name}`;
    if (type === "boolean") {
      return el("input", { id, name, type: "checkbox", checked: !!value, dataset: { kind: "boolean" } });
    }
    if (prop.enum) {
      return el("select", { id, name, dataset: { kind: "enum" } },
        prop.enum.map((v) => el("option", { value: v, selected: v === value }, v)));
    }
    if (type === "array") {
      return el("input", { id, name, type: "text", value: (value || []).join(", "), dataset: { kind: "int-list" },
        pattern: "\\s*\\d+(\\s*,\\s*\\d+)*\\s*", title: "comma-separated integers, e.g. 64, 64", required: true });
    }
    if (type === "integer" || type === "number") {
      return el("input", { id, name, type: "number", value: value ?? "", dataset: { kind: type, nullable: isNullable(prop) ? "1" : "" },
        min: prop.minimum, max: prop.maximum, step: type === "integer" ? "1" : "any",
        placeholder: isNullable(prop) ? "none" : "", required: !isNullable(prop) });
    }
    return el("input", { id, name, type: "text", value: value ?? "", dataset: { kind: "string" } });
  }

  function readInput(input) {
    const kind = input.dataset.kind;
    if (kind === "boolean") return input.checked;
    if (kind === "int-list") return input.value.split(",").map((s) => s.trim()).filter(Boolean).map(Number);
    if (kind === "integer" || kind === "number") {
      if (input.value.trim() === "") return input.dataset.nullable ? null : undefined;
      return Number(input.value);
    }
    return input.value;
  }

  function same(a, b) {
    return JSON.stringify(a) === JSON.stringify(b);
  }

  function effectiveDefaults() {
    const info = algoInfo(form().elements.algo.value);
    const preset = presetInfo(form().elements.preset.value);
    const values = {};
    for (const [name, prop] of Object.entries(info.config_schema.properties)) values[name] = prop.default;
    if (preset && preset.algo === info.algo) Object.assign(values, preset.overrides);
    return values;
  }

  function markField(wrapper) {
    const input = wrapper.querySelector("input, select");
    const name = input.name;
    const info = algoInfo(form().elements.algo.value);
    const preset = presetInfo(form().elements.preset.value);
    const value = readInput(input);
    const def = info.config_schema.properties[name].default;
    wrapper.classList.toggle("preset", !!(preset && name in preset.overrides));
    wrapper.classList.toggle("changed", !same(value, def));
    wrapper.classList.remove("invalid");
  }

  function buildConfigFields() {
    const info = algoInfo(form().elements.algo.value);
    const schema = info.config_schema;
    $("#config-title").textContent = `${schema.title} — ${info.algo}`;
    $("#config-description").textContent = info.description + (info.needs_demos ? "" : " (needs no demonstrations)");
    const defaults = effectiveDefaults();
    const fields = Object.entries(schema.properties).filter(([name]) => name !== "seed").map(([name, prop]) => {
      const value = name in fieldValues ? fieldValues[name] : defaults[name];
      const input = inputFor(name, prop, value);
      const label = baseType(prop) === "boolean"
        ? el("label", { for: input.id }, input, name)
        : el("label", { for: input.id }, name);
      const wrapper = el("div", { class: "field", dataset: { field: name } }, label,
        baseType(prop) === "boolean" ? null : input,
        el("p", { class: "help" }, prop.description || ""),
        el("span", { class: "range" }, rangeText(prop)));
      const onChange = () => {
        fieldValues[name] = readInput(input);
        markField(wrapper);
      };
      input.addEventListener("input", onChange);
      input.addEventListener("change", onChange);
      return wrapper;
    });
    clear($("#config-fields"), fields);
    for (const w of fields) markField(w);
    $("#demo-count").closest("fieldset").classList.toggle("hidden", !info.needs_demos);
    summary();
  }

  // Task settings: every TaskConfig field but the task's name (the task select). Left empty,
  // a field keeps the chosen task's own default, which the placeholder shows.
  const taskFields = () => Object.entries(settings.task.properties).filter(([name]) => name !== "name");

  function buildTaskFields() {
    clear($("#task-fields"), taskFields().map(([name, prop]) => {
      const id = `task-${name}`;
      const input = prop.enum
        ? el("select", { name: `task_${name}`, id }, el("option", { value: "" }, "task default"),
          prop.enum.map((v) => el("option", { value: v }, v)))
        : el("input", { name: `task_${name}`, id, type: "number", min: prop.minimum, max: prop.maximum,
          step: baseType(prop) === "integer" ? "1" : "any" });
      return el("label", { for: id, dataset: { field: `task_overrides.${name}` } }, name, input,
        el("small", { class: "muted" }, prop.description || ""));
    }));
    showTaskDefaults();
  }

  function showTaskDefaults() {
    const defaults = settings.task_defaults[form().elements.task.value] || {};
    for (const [name, prop] of taskFields()) {
      const input = $(`#task-${CSS.escape(name)}`);
      const value = defaults[name] ?? prop.default;
      if (prop.enum) input.options[0].textContent = `task default (${value})`;
      else input.placeholder = `task default: ${value}`;
    }
  }

  function demoSelector() {
    const kind = $("#demo-kind").value;
    const value = $("#demo-value").value.trim();
    const parts = [];
    if (kind === "success") parts.push("success");
    else if (kind !== "all") parts.push(`${kind}:${value}`);
    if ($("#demo-success-only").checked && kind !== "success") parts.push("success");
    return parts.length ? parts.join("+") : "all";
  }

  let countToken = 0;
  async function updateDemoCount() {
    const kind = $("#demo-kind").value;
    $("#demo-value").disabled = kind === "all" || kind === "success";
    const selector = demoSelector();
    $("#demo-selector").textContent = selector;
    const task = form().elements.task.value;
    const token = ++countToken;
    const params = new URLSearchParams({ task, limit: "1000" });
    const value = $("#demo-value").value.trim();
    if (["tag", "source", "demonstrator"].includes(kind)) {
      if (!value) { $("#demo-count").textContent = `type a ${kind}`; return; }
      params.set(kind, value);
    }
    if (kind === "success" || $("#demo-success-only").checked) params.set("success", "true");
    try {
      const page = await api(`/api/demos?${params}`);
      if (token !== countToken) return;
      let n = page.total;
      if (kind === "ids") {
        const wanted = new Set(value.split(",").map((x) => parseInt(x, 10)).filter((x) => !Number.isNaN(x)));
        n = page.demos.filter((d) => wanted.has(d.id)).length;
      }
      $("#demo-count").textContent = `${n} ${task} demo(s) selected`;
      $("#demo-count").dataset.count = String(n);
    } catch (error) {
      $("#demo-count").textContent = `cannot count: ${error.message}`;
    }
    summary();
  }

  function parseSeeds(text) {
    const seeds = [];
    for (const part of text.split(",").map((s) => s.trim()).filter(Boolean)) {
      const m = part.match(/^(\d+)\s*-\s*(\d+)$/);
      if (m) {
        for (let s = Number(m[1]); s <= Number(m[2]); s++) seeds.push(s);
      } else if (/^\d+$/.test(part)) {
        seeds.push(Number(part));
      } else {
        throw new Error(`bad seed ${JSON.stringify(part)}: use 0,1,2 or 0-4`);
      }
    }
    if (!seeds.length) throw new Error("give at least one seed");
    return seeds;
  }

  function summary() {
    const f = form().elements;
    let seeds = "?";
    try { seeds = parseSeeds(f.seeds.value).length; } catch (error) { seeds = "?"; }
    $("#launch-summary").textContent = `${seeds} run(s) of ${f.preset.value || f.algo.value} on ${f.task.value}`;
  }

  function body() {
    const f = form().elements;
    const config = {};
    for (const input of $("#config-fields").querySelectorAll("input, select")) {
      const value = readInput(input);
      if (value !== undefined) config[input.name] = value;
    }
    const taskOverrides = {};
    for (const [name, prop] of taskFields()) {
      const raw = f[`task_${name}`].value.trim();
      const numeric = ["integer", "number"].includes(baseType(prop));
      if (raw !== "") taskOverrides[name] = numeric ? Number(raw) : raw;
    }
    const out = { algo: f.algo.value, task: f.task.value, config, task_overrides: taskOverrides,
      seeds: parseSeeds(f.seeds.value), name: f.name.value.trim(), backend: f.backend.value };
    if (f.preset.value) out.preset = f.preset.value;
    if (algoInfo(out.algo).needs_demos) out.demos = demoSelector();
    return out;
  }

  function showFieldErrors(error) {
    for (const path of error.fields) {
      const key = path[0] === "config" ? path[1] : path.join(".");
      const target = path[0] === "config"
        ? $(`#config-fields [data-field="${CSS.escape(String(key))}"]`)
        : $(`#launch-form [data-field="${CSS.escape(String(key))}"]`);
      if (target) {
        target.classList.add("invalid");
        target.scrollIntoView({ block: "center", behavior: "smooth" });
      }
    }
  }

  async function launch(event) {
    event.preventDefault();
    const f = form();
    for (const w of f.querySelectorAll(".invalid")) w.classList.remove("invalid");
    if (!f.checkValidity()) {
      f.reportValidity();
      const bad = f.querySelector(":invalid");
      if (bad && bad.closest(".field")) bad.closest(".field").classList.add("invalid");
      return;
    }
    let request;
    try {
      request = body();
    } catch (error) {
      flash(error.message, "error");
      return;
    }
    const button = $("#launch-submit");
    button.disabled = true;
    try {
      const result = await api("/api/runs", { method: "POST", json: request });
      const links = el("span", {}, `Launched ${result.runs.length} run(s): `,
        result.runs.map((r, i) => [i ? ", " : "", el("a", { href: `/runs/${r.id}`, class: "launched-run" }, `#${r.id} (seed ${r.seed})`)]),
        " · ", el("a", { href: `/compare?groups=${encodeURIComponent(result.group_id)}` }, "compare the group"));
      flash("", "ok", { node: links, timeout: 0 });
      $("#launch-form").dataset.lastGroup = result.group_id;
      $("#launch-form").dataset.lastRuns = result.runs.map((r) => r.id).join(",");
      loadRuns();
    } catch (error) {
      if (error.fields && error.fields.length) showFieldErrors(error);
      reportError(error, "launch refused");
    } finally {
      button.disabled = false;
    }
  }

  function presetChanged() {
    const f = form().elements;
    const preset = presetInfo(f.preset.value);
    if (preset) f.algo.value = preset.algo;
    fieldValues = {};
    buildConfigFields();
  }

  function setupForm() {
    const f = form().elements;
    clear(f.preset, [...f.preset.options].slice(0, 1),
      catalogue.presets.map((p) => el("option", { value: p.name, title: JSON.stringify(p.overrides) }, `${p.name} (${p.algo})`)));
    clear(f.algo, catalogue.algorithms.map((a) => el("option", { value: a.algo, title: a.description }, a.algo)));
    clear(f.task, catalogue.tasks.map((t) => el("option", { value: t }, t)));
    const q = Dex.query();
    if (q.get("preset") && presetInfo(q.get("preset"))) f.preset.value = q.get("preset");
    else if (q.get("algo") && algoInfo(q.get("algo"))) f.algo.value = q.get("algo");
    if (f.preset.value) f.algo.value = presetInfo(f.preset.value).algo;
    buildTaskFields();
    buildConfigFields();
    f.preset.addEventListener("change", presetChanged);
    f.algo.addEventListener("change", () => {
      if (f.preset.value && presetInfo(f.preset.value).algo !== f.algo.value) f.preset.value = "";
      buildConfigFields();
      updateDemoCount();
    });
    f.task.addEventListener("change", () => { showTaskDefaults(); updateDemoCount(); });
    f.seeds.addEventListener("input", summary);
    for (const id of ["#demo-kind", "#demo-value", "#demo-success-only"]) {
      $(id).addEventListener("input", updateDemoCount);
      $(id).addEventListener("change", updateDemoCount);
    }
    $("#config-reset").addEventListener("click", () => { fieldValues = {}; buildConfigFields(); });
    form().addEventListener("submit", launch);
    updateDemoCount();
  }

  document.addEventListener("DOMContentLoaded", async () => {
    const ff = filterForm();
    const q = Dex.query();
    try {
      [catalogue, settings] = await Promise.all([api("/api/algorithms"), api("/api/settings")]);
    } catch (error) {
      reportError(error, "loading the algorithm catalogue and task settings");
      return;
    }
    clear(ff.elements.algo, [...ff.elements.algo.options].slice(0, 1), catalogue.algorithms.map((a) => el("option", { value: a.algo }, a.algo)));
    clear(ff.elements.task, [...ff.elements.task.options].slice(0, 1), catalogue.tasks.map((t) => el("option", { value: t }, t)));
    for (const name of ["status", "algo", "task", "tag", "q"]) ff.elements[name].value = q.get(name) || "";
    ff.addEventListener("change", loadRuns);
    let typing = null;  // search as the user types, once they pause
    ff.addEventListener("input", (e) => {
      if (e.target.name !== "tag" && e.target.name !== "q") return;
      clearTimeout(typing);
      typing = setTimeout(loadRuns, 300);
    });
    ff.addEventListener("submit", (e) => { e.preventDefault(); loadRuns(); });
    $("#compare-selected").addEventListener("click", () => {
      location.assign(`/compare?runs=${[...selected].sort((a, b) => a - b).join(",")}`);
    });
    setupForm();
    await loadRuns();
    document.body.dataset.ready = "1";
  });

  // Exposed for debugging and browser tests.
  window.__dexLaunch = { body: () => body(), parseSeeds };
})();
