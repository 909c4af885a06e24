/* Experiments page (/experiments): the list of experiments with their runs' status counts,
 * and the launch form — an experiment as JSON, pasted, read from a file or taken from the
 * shipped thesis experiments (GET /api/experiments/files); "Check" is a dry run that lists
 * the runs it would queue, "Launch" queues them (POST /api/experiments) and opens the
 * report. A 422 names the field of the experiment (e.g. variants.1.config.step_size). */
import { Dex } from "/static/api.js";

(() => {
  const { api, el, clear, $, when, flash, reportError, experimentSeeds } = Dex;
  let shipped = [];

  function counts(c) {
    const order = ["running", "queued", "succeeded", "failed", "cancelled"];
    return order.filter((s) => c[s]).map((s) => el("span", { class: `badge status-${s}` }, `${c[s]} ${s}`));
  }

  async function loadList() {
    const list = await api("/api/experiments");
    const head = el("thead", {}, el("tr", {}, ["Experiment", "Name", "Tasks", "Variants", "Seeds", "Runs", "Created"].map((h) => el("th", {}, h))));
    const rows = list.map((x) => el("tr", { dataset: { experimentId: x.id } },
      el("td", {}, el("a", { href: `/experiments/${x.id}` }, `#${x.id}`)),
      el("td", {}, el("a", { href: `/experiments/${x.id}` }, x.name)),
      el("td", {}, (x.spec.tasks || []).join(", ")),
      el("td", {}, (x.spec.variants || []).map((v) => v.name).join(" · ")),
      el("td", {}, experimentSeeds(x.spec)),
      el("td", {}, x.runs, " ", counts(x.status_counts)),
      el("td", {}, when(x.created_at))));
    const empty = list.length ? null : el("tr", {}, el("td", { class: "empty", colspan: 7 }, "No experiments yet: launch one below."));
    clear($("#experiments-table"), head, el("tbody", {}, rows, empty));
  }

  function spec() {
    const text = $("#experiment-spec").value.trim();
    if (!text) throw new Error("paste an experiment, pick a shipped one or choose a file");
    try {
      return JSON.parse(text);
    } catch (error) {
      throw new Error(`the experiment is not valid JSON: ${error.message}`);
    }
  }

  function setSpec(value, description) {
    $("#experiment-spec").value = typeof value === "string" ? value : JSON.stringify(value, null, 2);
    $("#experiment-description").textContent = description || "";
    $("#experiment-plan").textContent = "";
  }

  async function check() {
    try {
      const plan = await api("/api/experiments?dry_run=true", { method: "POST", json: spec() });
      const byVariant = new Map();
      for (const r of plan.runs) byVariant.set(r.variant, (byVariant.get(r.variant) || 0) + 1);
      $("#experiment-plan").textContent = `valid: ${plan.count} runs (${[...byVariant].map(([v, n]) => `${v}: ${n}`).join(", ")})`;
    } catch (error) {
      $("#experiment-plan").textContent = "";
      reportError(error, "checking the experiment");
    }
  }

  async function launch(event) {
    event.preventDefault();
    const button = $("#experiment-submit");
    button.disabled = true;
    try {
      const launched = await api("/api/experiments", { method: "POST", json: spec() });
      flash(`Experiment #${launched.id} queued: ${launched.runs} runs.`, "info");
      location.assign(`/experiments/${launched.id}`);
    } catch (error) {
      reportError(error, "launching the experiment");
    } finally {
      button.disabled = false;
    }
  }

  document.addEventListener("DOMContentLoaded", async () => {
    $("#experiment-form").addEventListener("submit", launch);
    $("#experiment-check").addEventListener("click", check);
    $("#experiment-shipped").addEventListener("change", (event) => {
      const file = shipped.find((f) => f.file === event.target.value);
      if (file) setSpec(file.spec, file.description);
    });
    $("#experiment-file").addEventListener("change", async (event) => {
      const file = event.target.files[0];
      if (file) setSpec(await file.text(), `from ${file.name}`);
    });
    try {
      [shipped] = await Promise.all([api("/api/experiments/files"), loadList()]);
      for (const f of shipped) $("#experiment-shipped").append(el("option", { value: f.file }, `${f.name} (${f.file})`));
    } catch (error) {
      reportError(error, "loading experiments");
    }
    document.body.dataset.ready = "1";
  });
})();
