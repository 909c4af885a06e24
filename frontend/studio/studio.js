// DexStudio studio page: one studio session per page, its viser scene in an iframe (same
// origin, socket relayed by our server), webcam hand tracking with MediaPipe Hands served by
// our server, landmarks streamed to the session's keypoint WebSocket, and controls that call
// the session's REST routes. Protocol: README "Keypoint stream protocol".
import { Dex } from "/static/api.js";

(() => {
  const $ = (id) => document.getElementById(id);
  const params = new URLSearchParams(location.search);
  const state = {
    session: null,
    ws: null,
    wsOpen: false,
    seq: 0,
    sent: [],      // send times (ms) for the sent-rate indicator
    camera: [],    // MediaPipe result times (ms)
    acks: [],      // state replies (ms)
    lastState: null,
    hands: null,
    handsReady: false,
    stream: null,
    running: false,
    errors: 0,
    sceneReadyMs: null, // page load → the hand's bodies in the viser scene (benchmarks read it)
    trackTimes: [], // when each hand-tracking inference finished (performance.now())
    pageFps: 0, // frames the page painted per second, last 2 s (meterPage)
    trackHz: 0, // hand-tracking inferences per second, last 2 s
  };
  window.dexStudio = state; // for tests and the curious

  // ------------------------------------------------------------------ REST
  // The dashboard's client (/static/api.js): CSRF header on changes, the login page on a
  // 401, and errors that name the offending field.
  const api = (method, path, body) => Dex.api(path, { method, json: body });

  const sessionPath = (suffix = "") => `/api/studio/sessions/${state.session.id}${suffix}`;

  function log(text, kind = "info") {
    const li = document.createElement("li");
    li.className = kind;
    li.textContent = `${new Date().toLocaleTimeString()} ${text}`;
    const list = $("log");
    list.prepend(li);
    while (list.children.length > 40) list.lastChild.remove();
  }

  async function command(fn) {
    try {
      return await fn();
    } catch (err) {
      log(err.message, "error");
      return null;
    }
  }

  // ------------------------------------------------------------------ session
  async function createSession() {
    const body = {
      task: params.get("task") || "relocate",
      demonstrator: params.get("demonstrator") || localStorage.getItem("dex.demonstrator") || "anonymous",
      input_source: params.get("source") || "webcam",
    };
    state.session = await api("POST", "/api/studio/sessions", body);
    $("session-id").textContent = `session ${state.session.id}`;
    $("dot-session").classList.add("on");
    // A few of viser's own client options pass through (e.g. ?fixedDpr=0.5 on slow GPUs).
    let viserUrl = state.session.viser_url;
    for (const key of ["fixedDpr", "showStats"]) {
      if (params.has(key)) viserUrl += `&${key}=${encodeURIComponent(params.get(key))}`;
    }
    $("viser").src = viserUrl;
    $("scene-placeholder").hidden = true;
    syncControls(state.session);
    openSocket();
  }

  // The session's choices (task, input, control mode: SessionSettings' enums) and the swarm
  // inputs (PSOConfig's defaults and bounds) come from GET /api/settings, what a session's
  // settings are checked against: the page repeats none of that vocabulary.
  const PSO_INPUTS = { n_particles: "pso-particles", iterations: "pso-iterations" };
  const SESSION_SELECTS = { task: "task", input_source: "source", control_mode: "control" };
  const LABELS = { stream: "keypoint stream", teleop: "teleoperation" }; // display names only
  async function applySettings() {
    const settings = await api("GET", "/api/settings");
    for (const [name, id] of Object.entries(SESSION_SELECTS)) {
      const select = $(id);
      select.replaceChildren(...settings.session.properties[name].enum.map((value) =>
        new Option(LABELS[value] || value, value)));
      // The session may have answered first: show its value, not the first option.
      if (state.session) select.value = state.session.settings[name];
    }
    const pso = settings.pso.properties;
    for (const [name, id] of Object.entries(PSO_INPUTS)) {
      const prop = pso[name];
      Object.assign($(id), { min: prop.minimum, max: prop.maximum, step: 1, value: prop.default,
        title: prop.description });
    }
  }

  function syncControls(s) {
    const st = s.settings;
    $("task").value = st.task;
    $("source").value = st.input_source;
    $("control").value = st.control_mode;
    $("pso").checked = st.pso_enabled;
    $("seed").value = st.seed;
    if (document.activeElement !== $("demonstrator")) $("demonstrator").value = st.demonstrator;
    $("teleop-controls").hidden = st.input_source !== "teleop";
  }

  // What the demonstrator needs to know about tracking: the camera sees no hand (MediaPipe,
  // at once), the server's view (lost after 0.5 s without frames, low landmark confidence),
  // and how far the robot's fingertips are from theirs.
  const TRACKING_TEXT = { none: "no frames yet", ok: "ok", low_confidence: "low confidence",
    lost: "hand lost", teleop: "teleoperation" };

  function renderTracking() {
    const s = state.session;
    const badge = $("tracking-badge");
    let text = "";
    if (state.running && state.cameraHand === false) text = "no hand in view";
    else if (s && ["lost", "low_confidence"].includes(s.tracking)) text = TRACKING_TEXT[s.tracking];
    badge.hidden = !text;
    badge.textContent = text;
    badge.classList.toggle("warn", text === TRACKING_TEXT.low_confidence);
    if (!s) return;
    $("tracking-state").textContent = TRACKING_TEXT[s.tracking] || s.tracking;
    $("tracking-error").textContent = s.tracking_error_mm === null ? "–" : `${s.tracking_error_mm.toFixed(0)} mm`;
  }

  function renderStatus(s) {
    const rec = s.recording;
    const rows = [
      ["mode", s.mode],
      ["steps", s.step],
      ["goal steps", `${s.goal_steps}${s.success ? " ✔ success" : ""}`],
      ["hand–object", `${s.palm_object_m.toFixed(3)} m`],
      ["PSO", s.settings.pso_enabled ? (s.pso_active ? "active" : "idle") : "off"],
      ["recording", `${rec.state} ${rec.steps}/${rec.max_steps}`],
      ["frames", `${s.frames_accepted} used · ${s.frames_superseded} superseded · ${s.frames_rejected} rejected`],
    ];
    if (s.playback) rows.push(["replay", `demo ${s.playback.demo_id} · ${s.playback.step + 1}/${s.playback.length}`]);
    if (s.watch) rows.push(["watch", `run ${s.watch.run_id} · episode ${s.watch.episode} · ${s.watch.successes} successes`]);
    const dl = $("status");
    dl.replaceChildren();
    for (const [k, v] of rows) {
      const dt = document.createElement("dt"); dt.textContent = k;
      const dd = document.createElement("dd"); dd.textContent = v;
      dl.append(dt, dd);
    }
    $("record").classList.toggle("active", rec.state === "recording");
    renderRecording(s);
    renderTracking();
    $("rate-control").textContent = `${s.control_rate_hz.toFixed(0)} Hz`;
    renderRealTime(s);
    $("dot-scene").classList.toggle("on", s.viewers > 0);
    const scrub = $("scrub");
    if (s.playback) {
      scrub.disabled = false;
      scrub.max = String(Math.max(0, s.playback.length - 1));
      if (document.activeElement !== scrub) scrub.value = String(s.playback.step);
    } else {
      scrub.disabled = true;
    }
  }

  // A status poll and a command race: a poll sent before a command's answer can arrive
  // after it, carrying the state from before the command ("idle" just after a recording
  // started made the hands-free loop miss that recording's stop and stall). Each command that
  // changes the recording or the layout bumps `commandEpoch`, and a poll's answer from an
  // older epoch is dropped: the next poll is at most 0.5 s away.
  let commandEpoch = 0;

  async function pollStatus() {
    if (!state.session) return;
    const epoch = commandEpoch;
    try {
      const s = await api("GET", sessionPath());
      $("dot-session").classList.add("on");
      if (epoch !== commandEpoch) return;
      state.session = s;
      renderStatus(s);
      if (document.activeElement?.tagName !== "SELECT") syncControls(s);
    } catch (err) {
      $("dot-session").classList.remove("on");
      log(`status: ${err.message}`, "error");
    }
  }

  // ------------------------------------------------------------------ keypoint socket
  function openSocket() {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const ws = new WebSocket(`${scheme}://${location.host}${state.session.keypoint_ws}`);
    state.ws = ws;
    ws.onopen = () => {
      state.wsOpen = true;
      $("dot-keypoints").classList.add("on");
    };
    ws.onclose = (event) => {
      state.wsOpen = false;
      $("dot-keypoints").classList.remove("on");
      if (event.code === 4404) {
        // The session is gone (server restarted, or it expired): start a new one.
        log("session closed by the server; starting a new one", "error");
        state.session = null;
        setTimeout(() => createSession().catch((err) => log(err.message, "error")), 1000);
        return;
      }
      // Reconnect while the session lives (flaky networks, a busy server).
      setTimeout(() => { if (state.session && state.ws === ws) openSocket(); }, 2000);
    };
    ws.onmessage = (event) => {
      const msg = JSON.parse(event.data);
      if (msg.type === "state") {
        state.lastState = msg;
        state.acks.push(performance.now());
      } else if (msg.type === "error") {
        state.errors += 1;
        log(`${msg.code}: ${msg.message}`, "error");
      } else if (msg.type === "recording") {
        log(`recording stopped after ${msg.steps} steps (${msg.reason})`);
      }
    };
  }

  function sendFrame(keypoints, confidence, handedness) {
    if (!state.wsOpen) return;
    state.seq += 1;
    state.ws.send(JSON.stringify({
      type: "keypoints", seq: state.seq, t: performance.now() / 1000,
      keypoints, confidence, handedness,
    }));
    state.sent.push(performance.now());
  }

  function rate(times) {
    const now = performance.now();
    while (times.length && times[0] < now - 1000) times.shift();
    return times.length;
  }

  setInterval(() => {
    $("rate-sent").textContent = `${rate(state.sent)} Hz`;
    $("rate-camera").textContent = `${rate(state.camera)} fps`;
    $("rate-acks").textContent = `${rate(state.acks)} Hz`;
  }, 500);

  // ------------------------------------------------------------------ MediaPipe Hands
  const HFOV_DEG = 60; // assumed horizontal field of view of a typical webcam

  function toMetricCamera(image, world, width, height) {
    // World landmarks are metric but centred on the hand; image landmarks give where the
    // hand is. Depth from apparent size (wrist → middle knuckle), then back-project the
    // wrist with a pinhole camera: OpenCV axes (x right, y down, z away), metres.
    const f = (width / 2) / Math.tan((HFOV_DEG * Math.PI / 180) / 2);
    const du = (image[9].x - image[0].x) * width, dv = (image[9].y - image[0].y) * height;
    const sizePx = Math.max(Math.hypot(du, dv), 1);
    const w0 = world[0], w9 = world[9];
    const sizeM = Math.hypot(w9.x - w0.x, w9.y - w0.y, w9.z - w0.z);
    const z = f * sizeM / sizePx;
    const wrist = [(image[0].x * width - width / 2) * z / f, (image[0].y * height - height / 2) * z / f, z];
    return world.map((p) => [wrist[0] + p.x - w0.x, wrist[1] + p.y - w0.y, wrist[2] + p.z - w0.z]);
  }

  const BONES = [[0, 1], [1, 2], [2, 3], [3, 4], [0, 5], [5, 6], [6, 7], [7, 8], [0, 9], [9, 10],
    [10, 11], [11, 12], [0, 13], [13, 14], [14, 15], [15, 16], [0, 17], [17, 18], [18, 19], [19, 20],
    [5, 9], [9, 13], [13, 17]];

  function drawLandmarks(image) {
    const canvas = $("overlay");
    const ctx = canvas.getContext("2d");
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    if (!image) return;
    ctx.strokeStyle = "#ff5ac8";
    ctx.lineWidth = 2;
    for (const [a, b] of BONES) {
      ctx.beginPath();
      ctx.moveTo(image[a].x * canvas.width, image[a].y * canvas.height);
      ctx.lineTo(image[b].x * canvas.width, image[b].y * canvas.height);
      ctx.stroke();
    }
    ctx.fillStyle = "#ffffff";
    for (const p of image) {
      ctx.beginPath();
      ctx.arc(p.x * canvas.width, p.y * canvas.height, 3, 0, 2 * Math.PI);
      ctx.fill();
    }
  }

  function onResults(results) {
    state.camera.push(performance.now());
    state.cameraResults = (state.cameraResults || 0) + 1; // MediaPipe results since the page loaded
    const image = results.multiHandLandmarks && results.multiHandLandmarks[0];
    const world = results.multiHandWorldLandmarks && results.multiHandWorldLandmarks[0];
    drawLandmarks(image);
    state.cameraHand = Boolean(image && world);
    renderTracking();
    if (!image || !world || !state.running) return;
    const video = $("video");
    const handed = results.multiHandedness && results.multiHandedness[0];
    // MediaPipe labels hands as if the image were mirrored; our camera image is not.
    const handedness = handed && handed.label === "Left" ? "right" : "left";
    const score = handed ? Math.min(1, Math.max(0, handed.score)) : 1;
    const keypoints = toMetricCamera(image, world, video.videoWidth || 640, video.videoHeight || 480);
    sendFrame(keypoints, new Array(21).fill(score), handedness);
  }

  async function initMediaPipe() {
    if (typeof Hands === "undefined") {
      $("mediapipe-status").textContent = "MediaPipe Hands not available (run npm ci in frontend/)";
      return;
    }
    const hands = new Hands({ locateFile: (file) => `/static/mediapipe/${file}` });
    hands.setOptions({
      maxNumHands: 1, modelComplexity: 1, selfieMode: false,
      minDetectionConfidence: 0.5, minTrackingConfidence: 0.5,
    });
    hands.onResults(onResults);
    state.hands = hands;
    try {
      await hands.initialize();
      // One blank frame loads the landmark model too, so the first camera frame is fast.
      const blank = document.createElement("canvas");
      blank.width = 64; blank.height = 64;
      await hands.send({ image: blank });
      state.handsReady = true;
      $("mediapipe-status").textContent = "MediaPipe Hands: ready (served by this server)";
    } catch (err) {
      $("mediapipe-status").textContent = `MediaPipe Hands failed: ${err}`;
      log(`MediaPipe: ${err}`, "error");
    }
  }

  async function startCamera() {
    if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
      log("no camera API in this browser: use teleoperation or a keypoint stream", "error");
      return;
    }
    try {
      state.stream = await navigator.mediaDevices.getUserMedia({ video: { width: 640, height: 480 } });
    } catch (err) {
      log(`camera: ${err.message} — use teleoperation instead`, "error");
      return;
    }
    const video = $("video");
    video.srcObject = state.stream;
    await video.play();
    state.running = true;
    $("camera-start").disabled = true;
    $("camera-stop").disabled = false;
    if (state.session && state.session.settings.input_source !== "webcam") {
      await command(() => api("PATCH", sessionPath(), { input_source: "webcam" }));
    }
    // MediaPipe runs on the page's main thread; on software WebGL one inference can take
    // longer than a frame, and back-to-back inferences left the page no time to paint. So the
    // tracker rests after each inference for as long as it took (at most half the main thread)
    // and never runs above ?trackHz= (default 30): the page keeps painting, the hand is
    // tracked at the rate this machine sustains (window.dexStudio.trackHz).
    const maxHz = Math.max(1, Number(new URLSearchParams(location.search).get("trackHz")) || 30);
    let nextAt = 0;
    const loop = async () => {
      if (!state.running) return;
      const now = performance.now();
      if (state.handsReady && video.readyState >= 2 && now >= nextAt) {
        const started = performance.now();
        await state.hands.send({ image: video });
        const took = performance.now() - started;
        state.trackTimes.push(performance.now());
        nextAt = performance.now() + Math.max(took, 1000 / maxHz - took);
      }
      if ("requestVideoFrameCallback" in video) video.requestVideoFrameCallback(loop);
      else requestAnimationFrame(loop);
    };
    loop();
  }

  // How the page keeps up: frames it painted (requestAnimationFrame) and hand-tracking
  // inferences per second over the last 2 s (window.dexStudio.pageFps / trackHz; the
  // studio benchmark reads them).
  function meterPage() {
    const frames = [];
    const tick = (t) => {
      frames.push(t);
      while (frames.length && frames[0] < t - 2000) frames.shift();
      while (state.trackTimes.length && state.trackTimes[0] < t - 2000) state.trackTimes.shift();
      state.pageFps = frames.length / 2;
      state.trackHz = state.trackTimes.length / 2;
      requestAnimationFrame(tick);
    };
    requestAnimationFrame(tick);
  }

  function stopCamera() {
    state.running = false;
    if (state.stream) state.stream.getTracks().forEach((t) => t.stop());
    state.stream = null;
    $("camera-start").disabled = false;
    $("camera-stop").disabled = true;
    drawLandmarks(null);
  }

  // ------------------------------------------------------------------ controls
  function bind() {
    $("camera-start").onclick = startCamera;
    $("camera-stop").onclick = stopCamera;
    const patch = (body) => command(async () => {
      const s = await api("PATCH", sessionPath(), body);
      state.session = s; syncControls(s); renderStatus(s);
    });
    $("task").onchange = () => patch({ task: $("task").value });
    $("source").onchange = () => patch({ input_source: $("source").value });
    $("control").onchange = () => patch({ control_mode: $("control").value });
    $("pso").onchange = () => patch({
      pso_enabled: $("pso").checked,
      pso: Object.fromEntries(Object.entries(PSO_INPUTS).filter(([, id]) => $(id).value !== "")
        .map(([name, id]) => [name, Number($(id).value)])),
    });
    $("demonstrator").onchange = () => {
      const name = $("demonstrator").value.trim();
      if (!name) return;
      localStorage.setItem("dex.demonstrator", name);
      patch({ demonstrator: name });
    };
    $("reset").onclick = () => command(async () => {
      const r = await api("POST", sessionPath("/reset"), { seed: Number($("seed").value) });
      log(`reset with seed ${r.seed}`);
    });
    $("calibrate").onclick = () => calibrateHand();
    $("record").onclick = () => startCountdown();
    $("stop").onclick = () => command(stopRecording);
    $("save").onclick = () => command(saveRecording);
    $("discard").onclick = () => command(discardRecording);
    $("auto-loop").onchange = () => {
      log($("auto-loop").checked ? "hands-free loop on: Space starts the first recording" : "hands-free loop off");
    };
    document.addEventListener("keydown", onKey);
    let graspTimer = null;
    $("grasp").oninput = () => {
      clearTimeout(graspTimer);
      graspTimer = setTimeout(() => command(() => api("POST", sessionPath("/teleop"), { grasp: Number($("grasp").value) })), 30);
    };
    $("replay").onclick = () => command(() => api("POST", sessionPath("/playback"), { demo_id: Number($("demo-id").value) }));
    $("scrub").oninput = () => command(() => api("POST", sessionPath("/playback/seek"), { step: Number($("scrub").value) }));
    $("play").onclick = () => command(() => api("POST", sessionPath("/playback/play"), {
      playing: !(state.session.playback?.playing || state.session.watch?.playing),
    }));
    $("live").onclick = () => command(() => api("POST", sessionPath("/live")));
    $("watch").onclick = () => command(() => api("POST", sessionPath("/watch"), { run_id: Number($("run-id").value) }));
    $("reward-field").onclick = () => command(async () => {
      const r = await api("POST", sessionPath("/reward-field"), { run_id: Number($("run-id").value) });
      log(`reward field: ${r.points} points (${r.source}), ${r.min.toFixed(2)} … ${r.max.toFixed(2)}`);
    });
  }

  // ------------------------------------------------------------------ hands-free recording
  // A demonstrator's hand is in the camera's view, not on the mouse: keys, a 3-2-1 countdown,
  // a recording frame with timer and steps left, and an optional loop that saves successful
  // episodes, resets to the next layout and counts down again.
  const COUNTDOWN_S = Math.max(0, Number(params.get("countdown") ?? 3));
  let countdown = null; // {timer, left} while counting down
  let lastRecordingState = "idle";

  function beep(frequency, seconds = 0.12) {
    try {
      const ctx = state.audio || (state.audio = new AudioContext());
      const osc = ctx.createOscillator();
      const gain = ctx.createGain();
      osc.frequency.value = frequency;
      gain.gain.value = 0.08;
      osc.connect(gain).connect(ctx.destination);
      osc.start();
      osc.stop(ctx.currentTime + seconds);
    } catch (err) {
      // No audio device (a headless browser): the countdown on screen is the cue.
    }
  }

  function startCountdown() {
    if (countdown || state.session?.recording?.state === "recording") return;
    const shown = $("countdown");
    const tick = () => {
      if (countdown.left <= 0) {
        shown.hidden = true;
        countdown = null;
        beep(1320, 0.25);
        command(async () => {
          noteRecording(await api("POST", sessionPath("/recording/start")));
          // Known to be recording from here on, whether or not a status poll (every 0.5 s)
          // catches it: a short recording can start and stop between two polls.
          lastRecordingState = "recording";
          log("recording");
          pollStatus();
        });
        return;
      }
      shown.textContent = String(countdown.left);
      shown.hidden = false;
      beep(660);
      countdown.left -= 1;
      countdown.timer = setTimeout(tick, 1000);
    };
    countdown = { left: COUNTDOWN_S, timer: null };
    state.countdown = countdown;
    tick();
  }

  function cancelCountdown() {
    if (!countdown) return false;
    clearTimeout(countdown.timer);
    countdown = null;
    $("countdown").hidden = true;
    log("countdown cancelled");
    return true;
  }

  // Calibration: the open hand held still for a few seconds; the server measures it from the
  // frames it received in that time, stores it for the demonstrator and uses it at once.
  const CALIBRATION_S = 3;
  async function calibrateHand() {
    const shown = $("calibration");
    const button = $("calibrate");
    button.disabled = true;
    try {
      for (let left = CALIBRATION_S; left > 0; left -= 1) {
        shown.textContent = `hold your open hand still in view… ${left}`;
        await new Promise((resolve) => setTimeout(resolve, 1000));
      }
      const r = await api("POST", sessionPath("/calibrate"), { seconds: CALIBRATION_S - 0.5 });
      const palm = r.human_palm_m === null ? "" : `, palm ${(r.human_palm_m * 100).toFixed(1)} cm`;
      shown.textContent = `calibrated ${r.demonstrator}: scale ${r.scale.toFixed(3)}${palm} (${r.frames} frames)`;
      log(`calibrated ${r.demonstrator}: scale ${r.scale.toFixed(3)}, fingers ` +
        Object.entries(r.finger_scale).map(([f, v]) => `${f} ${v.toFixed(2)}`).join(" "));
    } catch (err) {
      shown.textContent = `not calibrated: ${err.message}`;
      log(err.message, "error");
    } finally {
      button.disabled = false;
    }
  }

  // The commands' answers update what the page knows at once: keys must not act on a state
  // that is one status poll old (R after Enter was ignored as "still recording" under load).
  function noteRecording(status) {
    commandEpoch += 1;
    if (state.session && status) state.session.recording = { ...state.session.recording, ...status };
  }

  // Slow motion said out loud: the server measures its control loop against the MDP's
  // real time (backend/studio/tracking.py RealTimeMonitor) and says when it falls behind.
  function renderRealTime(s) {
    const rt = s.real_time;
    const behind = Boolean(rt && rt.behind);
    const box = $("realtime-warning");
    $("rate-control").classList.toggle("behind", behind);
    box.hidden = !behind;
    if (!behind) return;
    const pct = Math.round(100 * rt.factor);
    const causes = [];
    if (s.settings?.pso_enabled) causes.push("PSO is on (the most expensive part of a step)");
    causes.push("other sessions or training runs on this machine share its cores");
    box.textContent = `Slow motion: the simulation runs at ${pct} % of real time ` +
      `(${s.control_rate_hz.toFixed(0)} of ${rt.target_hz} steps per second), so the robot ` +
      `hand lags your hand. Likely: ${causes.join("; ")}. Takes recorded now say so ` +
      "(their real-time factor is stored with the demo).";
  }

  // Right after a take: will it train? The server's quality report in plain words, each
  // failed check with its hint (backend/sim/quality.py).
  function showVerdict(quality, prefix = "", realTimeFactor = null) {
    const box = $("take-verdict");
    if (!quality) { box.hidden = true; return; }
    box.hidden = false;
    box.dataset.verdict = quality.verdict;
    box.replaceChildren();
    const head = document.createElement("strong");
    head.textContent = `${prefix}${quality.summary}`;
    const list = document.createElement("ul");
    for (const c of quality.checks) {
      const item = document.createElement("li");
      item.className = c.ok === false ? "bad" : "ok";
      item.textContent = `${c.ok === false ? "✘" : c.ok ? "✔" : "·"} ${c.text}${c.hint ? ` — ${c.hint}` : ""}`;
      list.append(item);
    }
    if (realTimeFactor !== null && realTimeFactor !== undefined && realTimeFactor < 0.95) {
      const item = document.createElement("li");
      item.className = "bad";
      item.textContent = `✘ the take ran at ${Math.round(100 * realTimeFactor)} % of real time ` +
        "— the hand moved in slow motion; re-record once the machine keeps up";
      list.append(item);
    }
    box.append(head, list);
  }

  async function stopRecording() {
    const r = await api("POST", sessionPath("/recording/stop"));
    noteRecording(r);
    log(`stopped: ${r.steps} steps${r.success ? " (success)" : ""}`);
    showVerdict(r.quality, "", r.real_time_factor);
    return r;
  }

  async function saveRecording() {
    const r = await api("POST", sessionPath("/recording/save"), {});
    noteRecording({ state: "idle", steps: 0 });
    log(`saved demo ${r.demo_id} (${r.steps} steps)`);
    showVerdict(r.quality, `saved demo ${r.demo_id}: `);
    return r;
  }

  async function discardRecording() {
    const r = await api("POST", sessionPath("/recording/discard"));
    noteRecording(r);
    log(`discarded ${r.dropped_steps} steps`);
    return r;
  }

  async function resetNext() {
    const seed = (state.session?.settings?.seed ?? 0) + 1;
    const r = await api("POST", sessionPath("/reset"), { seed });
    commandEpoch += 1;
    if (state.session?.settings) state.session.settings.seed = r.seed; // R again: the next one
    $("seed").value = String(r.seed);
    log(`reset with seed ${r.seed}`);
    return r;
  }

  function onKey(event) {
    const t = event.target;
    // Typing into a field keeps its keys; buttons and checkboxes do not own Space/Enter here.
    const typing = t && ((t.tagName === "INPUT" && !["checkbox", "range", "button"].includes(t.type))
      || t.tagName === "SELECT" || t.tagName === "TEXTAREA");
    if (typing || event.ctrlKey || event.metaKey || event.altKey) return;
    const recording = state.session?.recording?.state;
    let handled = true;
    if (event.code === "Space") {
      if (countdown) cancelCountdown();
      else if (recording === "recording") command(stopRecording);
      else startCountdown();
    } else if (event.key === "Enter") {
      command(saveRecording);
    } else if (event.key === "Escape") {
      if (!cancelCountdown()) command(discardRecording);
    } else if (event.key === "Backspace") {
      // Re-record without the mouse: drop the last take and count down again.
      if (recording !== "recording" && !countdown) {
        command(async () => { await discardRecording(); showVerdict(null); }).then(() => startCountdown());
      }
    } else if (event.key === "r" || event.key === "R") {
      if (recording !== "recording") command(resetNext);
    } else {
      handled = false;
    }
    if (handled) event.preventDefault();
  }

  function renderRecording(s) {
    const rec = s.recording;
    const on = rec.state === "recording";
    $("scene").classList.toggle("recording", on);
    const indicator = $("rec-indicator");
    indicator.hidden = !on;
    if (on) {
      const seconds = (rec.steps / (s.settings.control_rate_hz || 100)).toFixed(1);
      indicator.textContent = `● REC ${seconds} s · ${Math.max(0, rec.max_steps - rec.steps)} steps left`;
    }
    const stopped = lastRecordingState === "recording" && rec.state === "stopped";
    lastRecordingState = rec.state;
    if (stopped && $("auto-loop").checked) autoLoopNext(rec);
  }

  // The loop's next round once a recording has stopped (at the horizon, or by Space).
  async function autoLoopNext(rec) {
    await command(async () => {
      if (rec.success) await saveRecording();
      else await discardRecording();
      await resetNext();
    });
    await pollStatus();
    startCountdown();
  }

  // The session ends with its page (a reload, a closed tab), not when the reaper finds it
  // idle 30 s later: a token may hold only a few sessions at once
  // (DEXSTUDIO_MAX_STUDIO_SESSIONS_PER_TOKEN), and a quick reload would find them taken.
  function closeWithPage() {
    window.addEventListener("pagehide", () => {
      if (!state.session) return;
      fetch(sessionPath(), { method: "DELETE", keepalive: true, credentials: "same-origin",
        headers: { "X-CSRF-Token": Dex.cookie("dex_csrf") } });
    });
  }

  async function main() {
    bind();
    meterPage();
    closeWithPage();
    const settingsLoaded = command(applySettings); // alongside the session's start
    try {
      await createSession();
    } catch (err) {
      $("scene-placeholder").textContent = `Could not start a session: ${err.message}`;
      log(err.message, "error");
      return;
    }
    await settingsLoaded;
    setInterval(pollStatus, 500);
    // MediaPipe's start (≈10 MB of wasm and models to compile) competes with viser's client
    // for the CPU: started together, the scene took 8–11 s to appear here (software WebGL,
    // a training run beside it) against 2–2.4 s alone. The scene comes first.
    await sceneReady(20000);
    if (params.get("mediapipe") !== "0") initMediaPipe();
    else $("mediapipe-status").textContent = "MediaPipe Hands: not loaded (?mediapipe=0)";
  }

  /** Resolves once the viser iframe's scene holds the hand (or after `timeoutMs`). */
  function sceneReady(timeoutMs) {
    const started = performance.now();
    return new Promise((resolve) => {
      const look = () => {
        let tree = null;
        try {
          tree = $("viser").contentWindow.__viserSceneTree; // same origin: /viser/
        } catch (err) {
          tree = null;
        }
        if (tree && tree.getState()["/studio/bodies/palm"]) {
          state.sceneReadyMs = performance.now();
          resolve(true);
        } else if (performance.now() - started > timeoutMs) {
          resolve(false);
        } else {
          setTimeout(look, 100);
        }
      };
      look();
    });
  }

  main();
})();
