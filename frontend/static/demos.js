/* Demonstrations: the table (filters, sorting, paging, selection → download / tag / delete,
 * upload) on /demos, and one demo's detail with its trajectory plots on /demos/{id}.
 * Filters, sorting and paging live in the URL, so a reload or a shared link shows the same
 * rows. */
import { Dex } from "/static/api.js";

(() => {
  const { api, el, clear, $, num, pct, when, plot, emptyPlot, color, plotText, flash, reportError } = Dex;
  const SOURCES = ["import", "studio", "stream", "webcam", "teleop", "synthetic", "retarget", "policy", "replay"];
  const CONTROL_PERIOD_S = 0.01; // frame_skip 5 × timestep 0.002 s: 100 Hz control
  const FILTERS = ["task", "demonstrator", "source", "pso", "success", "tag", "verdict", "created_after", "created_before"];
  const COLUMNS = [
    { key: "id", label: "ID", sort: "id", num: true },
    { key: "task", label: "Task", sort: "task" },
    { key: "demonstrator", label: "Demonstrator", sort: "demonstrator" },
    { key: "source", label: "Source", sort: "source" },
    { key: "pso", label: "PSO" },
    { key: "length", label: "Steps", sort: "length", num: true },
    { key: "success", label: "Success", sort: "success" },
    { key: "success_steps", label: "Goal steps", sort: "success_steps", num: true },
    { key: "quality", label: "Quality" },
    { key: "score", label: "Score", sort: "score", num: true },
    { key: "tags", label: "Tags" },
    { key: "created_at", label: "Created", sort: "created_at" },
    { key: "actions", label: "" },
  ];

  async function catalogue() {
    return api("/api/algorithms");
  }

  function fillSelect(select, values, { keepFirst = true } = {}) {
    const first = keepFirst ? [...select.options].slice(0, 1) : [];
    clear(select, first, values.map((v) => el("option", { value: v }, v)));
  }

  function successCell(value) {
    if (value === true) return el("span", { class: "ok", title: "met the task's success rule" }, "✓ yes");
    if (value === false) return el("span", { class: "bad" }, "✗ no");
    return el("span", { class: "muted", title: "no per-step goal recorded" }, "?");
  }

  // ================================================================== table page
  function tablePage() {
    const form = $("#demo-filters");
    const table = $("#demos-table");
    const state = { order_by: "id", descending: false, offset: 0, limit: 50 };
    const selected = new Map(); // id → record (for task checks and tag edits)
    let rows = [];
    let total = 0;
    let loadToken = 0;

    function readUrl() {
      const q = Dex.query();
      for (const name of FILTERS) {
        const input = form.elements[name];
        let value = q.get(name) || "";
        if (input.type === "date") value = value.slice(0, 10);
        input.value = value;
      }
      state.order_by = q.get("order_by") || "id";
      state.descending = q.get("descending") === "true";
      state.offset = Math.max(0, parseInt(q.get("offset") || "0", 10) || 0);
      state.limit = parseInt(q.get("limit") || "50", 10) || 50;
      form.elements.limit.value = String(state.limit);
    }

    function params() {
      const values = {};
      for (const name of FILTERS) {
        let value = form.elements[name].value.trim();
        if (!value) continue;
        if (name === "created_after") value = `${value}T00:00:00`;
        if (name === "created_before") value = `${value}T23:59:59.999`;
        values[name] = value;
      }
      return values;
    }

    function urlState() {
      const values = {};
      for (const name of FILTERS) values[name] = form.elements[name].value.trim();
      return { ...values, order_by: state.order_by === "id" ? "" : state.order_by,
        descending: state.descending ? "true" : "", offset: state.offset || "",
        limit: state.limit === 50 ? "" : state.limit };
    }

    async function load() {
      const token = ++loadToken;
      const query = new URLSearchParams({ ...params(), order_by: state.order_by,
        descending: String(state.descending), limit: String(state.limit), offset: String(state.offset) });
      Dex.setQuery(urlState());
      table.setAttribute("aria-busy", "true");
      try {
        const page = await api(`/api/demos?${query}`);
        if (token !== loadToken) return; // a newer filter change is on its way
        rows = page.demos;
        total = page.total;
        render();
      } catch (error) {
        reportError(error, "loading demos");
      } finally {
        table.removeAttribute("aria-busy");
      }
    }

    function header() {
      const allOnPage = rows.length > 0 && rows.every((r) => selected.has(r.id));
      const check = el("input", { type: "checkbox", "aria-label": "select all on this page",
        checked: allOnPage, onchange: (e) => {
          for (const r of rows) e.target.checked ? selected.set(r.id, r) : selected.delete(r.id);
          render();
        } });
      return el("thead", {}, el("tr", {}, el("th", {}, check), COLUMNS.map((c) => {
        const attrs = { class: [c.num ? "num" : "", c.sort ? "sort" : ""].join(" ").trim(),
          dataset: { column: c.key } };
        if (c.sort) {
          attrs["aria-sort"] = state.order_by === c.sort ? (state.descending ? "descending" : "ascending") : "none";
          attrs.title = `sort by ${c.label.toLowerCase()}`;
          attrs.onclick = () => {
            if (state.order_by === c.sort) state.descending = !state.descending;
            else { state.order_by = c.sort; state.descending = false; }
            state.offset = 0;
            load();
          };
        }
        return el("th", attrs, c.label);
      })));
    }

    function row(d) {
      const check = el("input", { type: "checkbox", "aria-label": `select demo ${d.id}`,
        checked: selected.has(d.id), onchange: (e) => {
          e.target.checked ? selected.set(d.id, d) : selected.delete(d.id);
          render();
        } });
      const cells = {
        id: el("a", { href: `/demos/${d.id}` }, `#${d.id}`),
        task: d.task, demonstrator: d.demonstrator, source: d.source,
        pso: d.pso_enabled ? `on (${d.pso_steps} steps)` : "off",
        length: num(d.length), success: successCell(d.success), success_steps: num(d.success_steps),
        score: num(d.score), tags: d.tags.map((t) => el("span", { class: "tag" }, t)),
        // The take's verdict as a badge; its summary and hints on hover.
        quality: d.quality ? el("span", { class: `badge verdict-${d.quality.verdict}`,
          title: [d.quality.summary, ...d.quality.checks.filter((c) => c.ok === false).map((c) => `✘ ${c.text}: ${c.hint}`)].join("\n") },
          d.quality.verdict) : el("span", { class: "muted", title: "no report yet: dexstudio demos quality" }, "—"),
        created_at: when(d.created_at),
        actions: el("a", { href: `/studio?demo=${d.id}`, title: "replay this demo in the studio" }, "replay"),
      };
      return el("tr", { class: selected.has(d.id) ? "selected" : "", dataset: { demoId: d.id, task: d.task } },
        el("td", {}, check),
        COLUMNS.map((c) => el("td", { class: c.num ? "num" : "", dataset: { column: c.key } }, cells[c.key])));
    }

    function render() {
      const body = el("tbody", {}, rows.length ? rows.map(row)
        : el("tr", {}, el("td", { class: "empty", colspan: COLUMNS.length + 1 }, "No demonstrations match these filters.")));
      clear(table, header(), body);
      table.dataset.total = String(total);
      table.dataset.rows = String(rows.length);
      const first = total ? state.offset + 1 : 0;
      const last = state.offset + rows.length;
      clear($("#pager"),
        el("button", { type: "button", class: "secondary", disabled: state.offset === 0,
          onclick: () => { state.offset = Math.max(0, state.offset - state.limit); load(); } }, "← previous"),
        el("span", { id: "pager-info" }, `${first}–${last} of ${num(total)}`),
        el("button", { type: "button", class: "secondary", disabled: last >= total,
          onclick: () => { state.offset += state.limit; load(); } }, "next →"));
      const n = selected.size;
      $("#selection-count").textContent = `${n} selected`;
      for (const id of ["#download-selected", "#tag-add", "#tag-remove", "#delete-selected", "#train-selected", "#dataset-save"]) $(id).disabled = n === 0;
      document.body.dataset.ready = "1";
    }

    async function downloadSelected() {
      const task = oneTask("One file");
      if (!task) return;
      const format = $("#download-format").value;
      const ids = [...selected.keys()].sort((a, b) => a - b).join(",");
      Dex.download(`/api/demos/export?${new URLSearchParams({ task, ids, format })}`);
    }

    function oneTask(action) {
      const taskSet = new Set([...selected.values()].map((d) => d.task));
      if (taskSet.size > 1) {
        flash(`${action} needs demos of one task; the selection spans ${[...taskSet].join(", ")}. ` +
          "Filter by task first.", "error");
        return null;
      }
      return [...taskSet][0];
    }

    // A run on exactly the selected demos (selector ids:…), e.g. the episodes just recorded
    // in the studio; the flash links to each run's page.
    async function trainSelected() {
      const task = oneTask("Training");
      if (!task) return;
      const text = $("#train-seeds").value.trim();
      const seeds = text ? text.split(/[\s,]+/).map((s) => Number(s)) : [0];
      if (seeds.some((s) => !Number.isInteger(s) || s < 0)) {
        flash(`Seeds must be whole numbers ≥ 0 separated by commas, got “${text}”.`, "error");
        return;
      }
      // A run trains in the MDP its demos were recorded in (position or velocity control).
      const controls = new Set([...selected.values()].map((d) => d.control_mode));
      if (controls.size > 1) {
        flash("Training needs demos of one control mode; the selection mixes " +
          `${[...controls].join(" and ")} control.`, "error");
        return;
      }
      const ids = [...selected.keys()].sort((a, b) => a - b).join(",");
      const request = { preset: $("#train-preset").value, task, demos: `ids:${ids}`, seeds };
      const [control] = controls;
      if (control !== "position") request.task_overrides = { control };
      const name = $("#train-name").value.trim();
      if (name) request.name = name;
      const button = $("#train-selected");
      button.disabled = true;
      try {
        const result = await api("/api/runs", { method: "POST", json: request });
        const links = el("span", {}, `Launched ${result.runs.length} ${request.preset} run(s) on ${selected.size} demo(s): `,
          result.runs.map((r, i) => [i ? ", " : "", el("a", { href: `/runs/${r.id}`, class: "launched-run" }, `#${r.id} (seed ${r.seed})`)]));
        flash("", "ok", { node: links, timeout: 0 });
      } catch (error) {
        reportError(error, "launch refused");
      } finally {
        button.disabled = selected.size === 0;
      }
    }

    // ---------------------------------------------------------------- datasets
    async function loadDatasets() {
      try {
        const list = await api("/api/datasets");
        const head = el("thead", {}, el("tr", {}, ["dataset", "task", "demos", "content hash", "from", "created", ""]
          .map((h) => el("th", {}, h))));
        const rowsOut = list.length ? [...list].reverse().map((d) => el("tr", { "data-reference": d.reference }, [
          el("td", {}, el("code", {}, d.reference)), el("td", {}, d.task), el("td", {}, String(d.demos)),
          el("td", { title: d.content_hash }, el("code", {}, d.content_hash.slice(0, 12))),
          el("td", { class: "muted" }, d.selector), el("td", { class: "muted" }, d.created_at.slice(0, 16).replace("T", " ")),
          el("td", {}, [el("button", { type: "button", class: "secondary", onclick: () => trainOn(d) }, "Train on it"), " ",
            el("a", { href: `/api/datasets/${encodeURIComponent(d.name)}/${d.version}/download?format=npz` }, "download"), " ",
            el("a", { download: "", href: `/api/datasets/${encodeURIComponent(d.name)}/${d.version}/download?format=lerobot`,
              title: "LeRobotDataset v3.0 folder, zipped (Parquet frames, metadata, an MP4 of the studio camera)" }, "LeRobot")]),
        ])) : el("tr", {}, el("td", { class: "empty", colspan: 7 }, "No datasets yet: select demos and save them as one."));
        clear($("#datasets-table"), head, el("tbody", {}, rowsOut));
        $("#datasets-table").dataset.count = String(list.length);
      } catch (error) {
        reportError(error, "loading datasets");
      }
    }

    async function saveDataset() {
      const task = oneTask("A dataset");
      if (!task) return;
      const name = $("#dataset-name").value.trim();
      if (!name) { flash("Name the dataset first.", "error"); return; }
      const ids = [...selected.keys()].sort((a, b) => a - b).join(",");
      try {
        const d = await api("/api/datasets", { method: "POST", json: {
          name, task, demos: `ids:${ids}`, description: $("#dataset-description").value.trim() } });
        flash(`Saved ${d.demos} demo(s) as dataset ${d.reference} (sha256 ${d.content_hash.slice(0, 12)}…).`, "ok");
        loadDatasets();
      } catch (error) {
        reportError(error, "saving the dataset");
      }
    }

    async function trainOn(dataset) {
      const request = { preset: $("#train-preset").value, task: dataset.task, demos: `dataset:${dataset.reference}`,
        seeds: ($("#train-seeds").value.trim() || "0").split(/[\s,]+/).map(Number) };
      try {
        const result = await api("/api/runs", { method: "POST", json: request });
        const links = el("span", {}, `Launched ${result.runs.length} ${request.preset} run(s) on dataset ${dataset.reference}: `,
          result.runs.map((r, i) => [i ? ", " : "", el("a", { href: `/runs/${r.id}`, class: "launched-run" }, `#${r.id}`)]));
        flash("", "ok", { node: links, timeout: 0 });
      } catch (error) {
        reportError(error, "launch refused");
      }
    }

    async function editTags(add) {
      const tag = $("#tag-input").value.trim();
      if (!tag) { flash("Type a tag first.", "error"); return; }
      let changed = 0;
      try {
        for (const demo of selected.values()) {
          const tags = add ? [...new Set([...demo.tags, tag])] : demo.tags.filter((t) => t !== tag);
          if (tags.length === demo.tags.length && tags.every((t, i) => t === demo.tags[i])) continue;
          const updated = await api(`/api/demos/${demo.id}`, { method: "PATCH", json: { tags } });
          selected.set(demo.id, updated);
          changed += 1;
        }
        flash(`${add ? "Tagged" : "Untagged"} ${changed} demo(s) with “${tag}”.`, "ok");
      } catch (error) {
        reportError(error, "editing tags");
      }
      load();
    }

    async function deleteSelected() {
      const ids = [...selected.keys()];
      if (!window.confirm(`Delete ${ids.length} demonstration(s)? This cannot be undone.`)) return;
      let deleted = 0;
      try {
        for (const id of ids) {
          await api(`/api/demos/${id}`, { method: "DELETE" });
          selected.delete(id);
          deleted += 1;
        }
        flash(`Deleted ${deleted} demo(s).`, "ok");
      } catch (error) {
        reportError(error, `deleted ${deleted} of ${ids.length}, then`);
      }
      load();
    }

    async function upload(event) {
      event.preventDefault();
      const uploadForm = event.target;
      const data = new FormData(uploadForm);
      for (const key of ["demonstrator", "format"]) if (!data.get(key)) data.delete(key);
      const button = uploadForm.querySelector("button[type=submit]");
      button.disabled = true;
      try {
        const result = await api("/api/demos/import", { method: "POST", form: data });
        flash(`Imported ${result.ids.length} ${result.task} demo(s) from a ${result.format} file (ids ${result.ids[0]}–${result.ids[result.ids.length - 1]}).`, "ok");
        uploadForm.reset();
        load();
      } catch (error) {
        reportError(error, "import refused, nothing stored");
      } finally {
        button.disabled = false;
      }
    }

    let debounce = null;
    function filtersChanged(event) {
      if (event.target.name === "limit") state.limit = parseInt(event.target.value, 10);
      state.offset = 0;
      clearTimeout(debounce);
      debounce = setTimeout(load, event.type === "input" ? 300 : 0);
    }

    document.addEventListener("DOMContentLoaded", async () => {
      try {
        const { tasks: names, presets } = await catalogue();
        fillSelect(form.elements.task, names);
        fillSelect($("#upload-form").elements.task, names, { keepFirst: false });
        fillSelect($("#train-preset"), presets.map((p) => p.name), { keepFirst: false });
        if (presets.some((p) => p.name === "DAPG")) $("#train-preset").value = "DAPG";
      } catch (error) {
        reportError(error, "loading tasks");
      }
      fillSelect(form.elements.source, SOURCES);
      readUrl();
      form.addEventListener("change", filtersChanged);
      form.addEventListener("input", (e) => { if (e.target.type === "text") filtersChanged(e); });
      form.addEventListener("submit", (e) => e.preventDefault());
      form.addEventListener("reset", () => setTimeout(() => { state.offset = 0; state.order_by = "id"; state.descending = false; load(); }, 0));
      $("#download-selected").addEventListener("click", downloadSelected);
      $("#tag-add").addEventListener("click", () => editTags(true));
      $("#tag-remove").addEventListener("click", () => editTags(false));
      $("#delete-selected").addEventListener("click", deleteSelected);
      $("#train-selected").addEventListener("click", trainSelected);
      $("#dataset-save").addEventListener("click", saveDataset);
      loadDatasets();
      $("#clear-selection").addEventListener("click", () => { selected.clear(); render(); });
      $("#upload-form").addEventListener("submit", upload);
      load();
    });
  }

  // ================================================================== detail page
  function intervals(flags, times) {
    const out = [];
    let start = null;
    flags.forEach((on, i) => {
      if (on && start === null) start = i;
      if ((!on || i === flags.length - 1) && start !== null) {
        const end = on ? i : i - 1;
        out.push([times[start], times[end] + CONTROL_PERIOD_S]);
        start = null;
      }
    });
    return out;
  }

  function detailPage() {
    const demoId = parseInt(location.pathname.split("/").pop(), 10);

    function meta(demo) {
      const items = [
        ["Task", demo.task], ["Demonstrator", demo.demonstrator], ["Source", demo.source],
        ["Control mode", demo.control_mode],
        ["PSO", demo.pso_enabled ? `on — active on ${demo.pso_steps} of ${demo.length} steps` : "off"],
        ["PSO settings", Object.keys(demo.pso_settings).length ? JSON.stringify(demo.pso_settings) : "—"],
        ["Length", `${demo.length} steps (${(demo.length * CONTROL_PERIOD_S).toFixed(2)} s)`],
        ["Observation / action", `${demo.obs_dim} / ${demo.act_dim} dims`],
        ["Success", demo.success === null ? "unknown" : (demo.success ? "yes" : "no")],
        ["Goal steps", `${demo.success_steps}`], ["Score (return)", num(demo.score)],
        ["Keypoints", demo.has_keypoints ? "recorded" : "none"],
        ["Lineage", demo.extra.trimmed_from ? `steps ${demo.extra.trimmed_from.start}–${demo.extra.trimmed_from.stop} of demo #${demo.extra.trimmed_from.demo_id}` : "—"],
        ["Created", when(demo.created_at)],
      ];
      clear($("#demo-meta"), items.map(([k, v]) => [el("dt", {}, k), el("dd", {}, v)]));
      $("#demo-edit").elements.tags.value = demo.tags.join(", ");
      $("#demo-edit").elements.notes.value = demo.notes;
    }

    function actions(demo) {
      clear($("#demo-actions"),
        el("a", { class: "button", href: `/studio?demo=${demo.id}` }, "▶ Replay in studio"),
        ["dapg", "npz", "json"].map((f) => el("a", { class: "button", download: "",
          href: `/api/demos/${demo.id}/download?format=${f}` }, `Download ${f === "dapg" ? "DAPG pickle" : f.toUpperCase()}`)),
        el("button", { type: "button", class: "danger", onclick: async () => {
          if (!window.confirm(`Delete demo #${demo.id}? This cannot be undone.`)) return;
          try {
            await api(`/api/demos/${demo.id}`, { method: "DELETE" });
            location.assign("/demos");
          } catch (error) {
            reportError(error, "deleting");
          }
        } }, "Delete"));
    }

    /** The demo's video (rendered by the server on the first view, then cached). */
    async function loadDemoVideo(demo) {
      const res = await Dex.loadVideo($("#demo-video"), $("#demo-video-status"), `/api/demos/${demo.id}/video`,
        "rendering the video (the first view of a demo takes a few seconds)…");
      if (!res) return;
      const replayed = res.headers.get("X-Video-Source") === "replayed";
      $("#demo-video-status").textContent = `${res.headers.get("X-Video-Frames")} frames at ${res.headers.get("X-Video-Fps")} fps ` +
        `(real time) from the ${res.headers.get("X-Video-Camera")} camera` +
        (replayed ? "; this demo stores no joint positions, so the video re-simulates its recorded actions from its initial state" : "");
    }

    function plots(demo, series) {
      const s = series.series;
      const t = s.step.map((i) => i * CONTROL_PERIOD_S);
      const stepHover = (label, unit) => `t = %{x:.2f} s (step %{customdata})<br>${label}: %{y:.4f} ${unit}<extra></extra>`;
      const psoBands = s.pso_active ? intervals(s.pso_active, t).map(([x0, x1]) => ({
        type: "rect", xref: "x", yref: "paper", x0, x1, y0: 0, y1: 1,
        fillcolor: "rgba(130,80,223,0.12)", line: { width: 0 }, layer: "below" })) : [];
      const distanceTraces = [];
      let title = "Distances over time";
      const layout = { xaxis: { title: { text: "time (s)" } }, yaxis: { title: { text: "distance (m)" }, rangemode: "tozero" }, shapes: psoBands };
      if (s.object_target_distance) {
        distanceTraces.push({ name: "object–target distance", x: t, y: s.object_target_distance, customdata: s.step,
          line: { color: color(0) }, hovertemplate: stepHover("object–target", "m") });
      }
      if (s.palm_object_distance) {
        distanceTraces.push({ name: "palm–object distance", x: t, y: s.palm_object_distance, customdata: s.step,
          line: { color: color(1) }, hovertemplate: stepHover("palm–object", "m") });
      }
      if (s.palm_handle_distance) {
        distanceTraces.push({ name: "palm–handle distance", x: t, y: s.palm_handle_distance, customdata: s.step,
          line: { color: color(1) }, hovertemplate: stepHover("palm–handle", "m") });
      }
      if (s.door_hinge) {
        distanceTraces.push({ name: "door hinge angle", x: t, y: s.door_hinge, customdata: s.step, yaxis: "y2",
          line: { color: color(2) }, hovertemplate: stepHover("hinge", "rad") });
        layout.yaxis2 = { title: { text: "hinge angle (rad)" }, overlaying: "y", side: "right", showgrid: false, automargin: true };
        layout.margin = { r: 72 };
        layout.shapes = [...psoBands, { type: "line", xref: "paper", yref: "y2", x0: 0, x1: 1, y0: 1.35, y1: 1.35,
          line: { dash: "dot", color: color(2), width: 1 } }];
        layout.annotations = [{ xref: "paper", yref: "y2", x: 0, y: 1.35, yanchor: "bottom", xanchor: "left",
          text: "door open: hinge ≥ 1.35 rad", showarrow: false, font: { size: 10, color: "#6e7781" } }];
        title = "Palm–handle distance and door angle over time";
      }
      if (demo.task === "relocate") {
        layout.shapes = [...psoBands, { type: "line", xref: "paper", x0: 0, x1: 1, y0: 0.1, y1: 0.1,
          line: { dash: "dot", color: "#8c959f", width: 1 } }];
        layout.annotations = [{ xref: "paper", x: 1, y: 0.1, yanchor: "bottom", xanchor: "right",
          text: "success radius 0.1 m", showarrow: false, font: { size: 10, color: "#6e7781" } }];
        title = "Object–target and palm–object distance over time";
      }
      if (psoBands.length) title += " (shaded: PSO active)";
      if (distanceTraces.length) plot("distances", $("#plot-distances"), distanceTraces, { title, ...layout });
      else emptyPlot("distances", $("#plot-distances"), title, `No distance series for ${demo.task}.`);

      const activity = [];
      if (s.pso_active) {
        activity.push({ name: "PSO active", x: t, y: s.pso_active, customdata: s.step, line: { shape: "hv", color: "#8250df" },
          fill: "tozeroy", fillcolor: "rgba(130,80,223,0.25)",
          hovertemplate: "t = %{x:.2f} s (step %{customdata})<br>PSO active: %{y}<extra></extra>" });
      }
      if (s.goal_achieved) {
        activity.push({ name: "goal achieved", x: t, y: s.goal_achieved, customdata: s.step,
          line: { shape: "hv", color: color(2), dash: "dash" },
          hovertemplate: "t = %{x:.2f} s (step %{customdata})<br>goal achieved: %{y:.0f}<extra></extra>" });
      }
      const activityTitle = s.pso_active ? `PSO activity and goal (PSO on ${demo.pso_steps} of ${demo.length} steps)`
        : "Goal achieved per step (PSO off: no activity recorded)";
      if (activity.length) {
        plot("pso", $("#plot-pso"), activity, { title: activityTitle, xaxis: { title: { text: "time (s)" } },
          yaxis: { title: { text: "active" }, tickvals: [0, 1], ticktext: ["off", "on"], range: [-0.05, 1.1] } });
      } else {
        emptyPlot("pso", $("#plot-pso"), activityTitle, "No PSO or goal series stored for this demo.");
      }
      plot("reward", $("#plot-reward"), [{ name: "reward", x: t, y: s.reward, customdata: s.step,
        line: { color: color(4) }, hovertemplate: stepHover("reward", "") }], {
        title: `Task reward per step (return ${num(demo.score)})`, showlegend: false,
        xaxis: { title: { text: "time (s)" } }, yaxis: { title: { text: "reward per step" } } });
    }

    let current = null;

    function quality(demo) {
      current = demo;
      const q = demo.quality;
      const box = $("#demo-verdict");
      if (q) {
        clear(box, el("p", {}, el("span", { class: `badge verdict-${q.verdict}` }, q.verdict), " ", q.summary),
          el("ul", {}, q.checks.map((c) => el("li", { class: c.ok === false ? "bad" : "" },
            `${c.ok === false ? "✘" : c.ok ? "✔" : "·"} ${c.text}${c.hint ? ` — ${c.hint}` : ""}`))));
        box.dataset.verdict = q.verdict;
      }
      $("#demo-label").textContent = `label: ${demo.success === null ? "unknown" : demo.success ? "success" : "failure"}`
        + ` · rating: ${demo.rating ?? "none"}`;
      $("#demo-trim").elements.stop.value = String(demo.length);
      $("#demo-trim").elements.stop.max = String(demo.length);
    }

    async function label(change) {
      try {
        const demo = await api(`/api/demos/${demoId}`, { method: "PATCH", json: change });
        meta(demo);
        quality(demo);
        flash(`Labelled demo #${demo.id}: ${Object.entries(change).map(([k, v]) => `${k} ${v}`).join(", ")}.`, "ok");
      } catch (error) {
        reportError(error, "labelling");
      }
    }

    /** The next or previous demo of the same task (keyboard review). */
    async function neighbour(step) {
      const q = new URLSearchParams({ task: current.task, order_by: "id", descending: String(step < 0), limit: "50" });
      const page = await api(`/api/demos?${q}`);
      const next = page.demos.find((d) => (step > 0 ? d.id > demoId : d.id < demoId));
      if (next) location.assign(`/demos/${next.id}`);
      else flash(step > 0 ? "This is the last demo of the task." : "This is the first demo of the task.", "info");
    }

    function onKey(event) {
      const t = event.target;
      if (!current || (t && ["INPUT", "TEXTAREA", "SELECT"].includes(t.tagName)) || event.ctrlKey || event.metaKey || event.altKey) return;
      const video = $("#demo-video");
      let handled = true;
      if (event.key === "j" || event.key === "ArrowRight") neighbour(1);
      else if (event.key === "k" || event.key === "ArrowLeft") neighbour(-1);
      else if (event.key === "p") { if (video.paused) video.play(); else video.pause(); }
      else if (event.key === "s") label({ success: true });
      else if (event.key === "f") label({ success: false });
      else if (/^[1-5]$/.test(event.key)) label({ rating: Number(event.key) });
      else handled = false;
      if (handled) event.preventDefault();
    }

    document.addEventListener("DOMContentLoaded", async () => {
      document.addEventListener("keydown", onKey);
      $("#demo-trim").addEventListener("submit", async (event) => {
        event.preventDefault();
        const f = event.target.elements;
        try {
          const made = await api(`/api/demos/${demoId}/trim`, { method: "POST", json: {
            start: Number(f.start.value), stop: Number(f.stop.value) } });
          flash("", "ok", { node: el("span", {}, `Kept steps ${f.start.value}–${f.stop.value} as `,
            el("a", { href: `/demos/${made.id}`, class: "trimmed-demo" }, `demo #${made.id}`),
            ` (${made.quality ? made.quality.summary : "no report"}); this demo is unchanged.`), timeout: 0 });
        } catch (error) {
          reportError(error, "trimming");
        }
      });
      $("#demo-edit").addEventListener("submit", async (event) => {
        event.preventDefault();
        const f = event.target.elements;
        try {
          const demo = await api(`/api/demos/${demoId}`, { method: "PATCH", json: {
            tags: f.tags.value.split(",").map((x) => x.trim()).filter(Boolean), notes: f.notes.value } });
          meta(demo);
          flash("Saved.", "ok");
        } catch (error) {
          reportError(error, "saving");
        }
      });
      try {
        const [demo, series] = await Promise.all([api(`/api/demos/${demoId}`), api(`/api/demos/${demoId}/series`)]);
        document.title = `Demo #${demo.id} · DexStudio`;
        $("#crumb").textContent = `#${demo.id}`;
        $("#demo-title").textContent = `Demo #${demo.id}: ${demo.task} by ${demo.demonstrator}`;
        meta(demo);
        quality(demo);
        actions(demo);
        plots(demo, series);
        document.body.dataset.ready = "1";
        loadDemoVideo(demo);
      } catch (error) {
        reportError(error, `loading demo ${demoId}`);
      }
    });
  }

  if (document.body.dataset.page === "demo") detailPage();
  else tablePage();
})();
