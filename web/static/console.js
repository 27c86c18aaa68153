// Reflex Station operator console: plain JavaScript, no build step, no external libraries.
// Telemetry arrives on /ws/telemetry (one JSON sample per 25 Hz control tick); all camera views
// arrive as JPEG frames on one /ws/video socket. Plots are redrawn once per animation frame.
"use strict";

const $ = (id) => document.getElementById(id);
// Signed in by the HttpOnly session cookie (from /login); REST and WebSockets both carry it.
const wsBase = (location.protocol === "https:" ? "wss://" : "ws://") + location.host;
const WS_UNAUTHENTICATED = 4401;
function toSignIn() { location.replace("/login?next=" + encodeURIComponent(location.pathname)); }

const HISTORY_S = 10;           // F_n plot window
const VIDEO_WINDOW_S = 5;       // frame rates are counted over this window of wall time
const LATENCY_WINDOW_S = 10;    // telemetry latency percentiles over this window
const STALE_AFTER_S = 2;        // no telemetry for this long: the badge says so (a busy page or server)
const state = {
  samples: [],                  // {t, l, r, m, slip}
  thresholds: null,
  latest: null,
  slipCount: 0,
  latencies: [],                // {at: receipt wall s, ms}
  video: {},                    // stream -> {arrivals: [performance.now() ms], latencyMs}
  session: null,
  socketOpen: false,
  lastSampleAt: 0,              // performance.now() of the newest telemetry sample
  stopping: null,               // {episode, since} while this page's Stop & save is in flight
  trashShown: false,            // the Trash view was opened (it refreshes with the episode list)
  roles: [],                    // the signed-in user's roles (Empty trash is for admins)
};

function toast(msg, err) {
  const el = $("toast");
  el.textContent = msg;
  el.className = "show" + (err ? " err" : "");
  clearTimeout(toast.timer);
  toast.timer = setTimeout(() => { el.className = ""; }, err ? 4000 : 1500);
}

async function api(method, path, body) {
  const headers = { "Content-Type": "application/json" };
  const res = await fetch("/api" + path, { method, headers, credentials: "same-origin",
                                           body: body === undefined ? undefined : JSON.stringify(body) });
  let data = null;
  try { data = await res.json(); } catch (e) { data = null; }
  if (res.status === 401) { toSignIn(); throw new Error("not signed in"); }
  if (!res.ok) {
    let reason = data && data.detail;
    if (Array.isArray(reason)) reason = reason.map((d) => (d.loc || []).join(".") + ": " + d.msg).join("; ");
    toast(`${method} ${path}: ${res.status} ${reason || res.statusText}`, true);
    throw new Error(reason || res.statusText);
  }
  if (data && data.session) applySession(data.session);
  return data;
}

// --- telemetry ---------------------------------------------------------------------------------

function connectTelemetry() {
  const ws = new WebSocket(wsBase + "/ws/telemetry");
  ws.onopen = () => { state.socketOpen = true; renderConnection(); };
  ws.onclose = (ev) => {
    state.socketOpen = false;
    renderConnection();
    if (ev.code === WS_UNAUTHENTICATED) { toSignIn(); return; }
    setTimeout(connectTelemetry, 1000);
  };
  ws.onmessage = (ev) => onTelemetry(JSON.parse(ev.data));
}

// One badge for the telemetry link: live (a sample within STALE_AFTER_S), no data for N s (socket open
// but nothing arrives: server or page busy), or offline (socket closed, reconnecting every second).
function renderConnection() {
  const el = $("conn");
  const age = (performance.now() - state.lastSampleAt) / 1000;
  if (!state.socketOpen && !state.lastSampleAt) { el.textContent = "connecting…"; el.className = "badge"; return; }
  if (!state.socketOpen) { el.textContent = "offline, reconnecting"; el.className = "badge bad"; return; }
  if (!state.lastSampleAt || age > STALE_AFTER_S) {
    el.textContent = state.lastSampleAt ? `no data for ${fmt(age, 0)} s` : "connected, waiting for data";
    el.className = "badge warn";
    return;
  }
  el.textContent = "live";
  el.className = "badge ok";
}

// p-th percentile (0..1) of a sorted array; null when it is empty.
function percentile(sorted, p) {
  if (!sorted.length) return null;
  return sorted[Math.min(sorted.length - 1, Math.floor(p * sorted.length))];
}

function onTelemetry(s) {
  const now = Date.now() / 1000;
  state.lastSampleAt = performance.now();
  if (s.tick_wall_s) state.latencies.push({ at: now, ms: 1000 * (now - s.tick_wall_s) });
  while (state.latencies.length && state.latencies[0].at < now - LATENCY_WINDOW_S) state.latencies.shift();
  state.latest = s;
  state.thresholds = s.thresholds;
  const slip = s.slip.left || s.slip.right;
  if (slip) state.slipCount += 1;
  state.samples.push({ t: s.t_s, l: s.fn.left, r: s.fn.right, m: s.fn.min, slip });
  while (state.samples.length && state.samples[0].t < s.t_s - HISTORY_S) state.samples.shift();
  if (state.samples.length > 1 && state.samples[state.samples.length - 2].t > s.t_s) state.samples = [state.samples.pop()];
  applySession(Object.assign({}, s.session, { recording: s.recording, loop: s.loop_status, devices: s.devices }));
  renderNumbers(s);
}

const fmt = (v, d = 2) => (v === null || v === undefined ? "—" : Number(v).toFixed(d));

function renderNumbers(s) {
  const st = $("ctrl-state");
  st.textContent = s.state;
  st.className = "badge state state-" + s.state;
  $("fn-values").textContent = `${fmt(s.fn.left)} / ${fmt(s.fn.right)} / ${fmt(s.fn.min)}`;
  $("gripper-values").textContent = `${fmt(s.gripper.opening_mm, 1)} mm / ${fmt(s.gripper.effort_nm, 3)} N·m`;
  $("command-value").textContent = `${fmt(s.gripper.command_mm, 1)} mm (${s.action})`;
  $("slip-count").textContent = String(state.slipCount);
  if (s.events.length) $("events").textContent = s.events.join(", ");
  $("loop-hz").textContent = s.loop.hz === null ? "—" : `${fmt(s.loop.hz, 1)} Hz (step ${s.step})`;
  $("loop-jitter").textContent = s.loop.jitter_ms === null ? "—" : `${fmt(s.loop.jitter_ms, 1)} ms / ${fmt(s.loop.worst_deviation_ms, 1)} ms`;
  $("loop-overruns").textContent = String(s.loop.overruns);
  const d = s.dropped;
  $("dropped").textContent = `recorder refused ${d.recording_refused}, skipped ${d.recording_skipped}, telemetry skipped ${d.telemetry_pump}`;
  renderLatency();
}

function renderLatency() {
  const now = Date.now() / 1000;
  while (state.latencies.length && state.latencies[0].at < now - LATENCY_WINDOW_S) state.latencies.shift();
  const lat = state.latencies.map((x) => x.ms).sort((a, b) => a - b);
  $("telemetry-latency").textContent = lat.length < 2 ? "—" :
    `p50 ${fmt(percentile(lat, 0.5), 1)} ms, p95 ${fmt(percentile(lat, 0.95), 1)} ms (${lat.length} samples)`;
}

const SAFETY_TEXT = { armed: "ARMED", disarmed: "DISARMED", estop: "E-STOP", fault: "FAULT" };

// Why a control is refused now (its tooltip), or "" when it may be used.
function refusal(s, what) {
  const rec = s.recording, saving = s.saving || state.stopping, sc = s.scripted;
  const latched = s.estopped ? "refused while the emergency stop is latched: press Re-arm first" : "";
  switch (what) {
    case "arm": return s.armed && !s.estopped ? "already armed" : "";
    case "disarm": return s.armed ? "" : "not armed";
    case "mode": return rec ? "one episode has one mode: stop the recording first" : sc ? "the scripted operator is running" : saving ? "saving the episode…" : "";
    case "gripper": return latched || (s.mode !== "manual" ? "manual mode only (the reflex owns the gripper)" : !s.armed ? "arm first" : sc ? "the scripted operator is using the buttons" : "");
    case "record": return latched || (rec ? "already recording" : saving ? "saving the episode…" : "");
    case "stop": return !rec ? "not recording" : saving ? "saving the episode…" : "";
    case "reset": return latched || (rec ? "stop or discard the recording first" : sc ? "the scripted operator is running" : saving ? "saving the episode…" : "");
    case "scripted": return latched || (sc ? "already running" : rec ? "a recording is open" : saving ? "saving the episode…" : "");
    case "leader": return latched || (sc ? "the scripted operator drives the leader" : "");
  }
  return "";
}

function gate(id, s, what) {
  const why = refusal(s, what);
  const el = $(id);
  el.disabled = !!why;
  el.title = why || el.dataset.help || "";
}

function applySession(s) {
  if (!s) return;
  state.session = s;
  for (const b of document.querySelectorAll("#mode-switch button")) {
    b.classList.toggle("on", b.dataset.mode === s.mode);
    gate(b.id, s, "mode");
  }
  const safety = (s.safety && s.safety.state) || (s.estopped ? "estop" : s.armed ? "armed" : "disarmed");
  const badge = $("safety");
  badge.textContent = SAFETY_TEXT[safety] || safety;
  badge.className = "safety safety-" + safety;
  badge.title = (s.safety && s.safety.reason) || "robot safety state";
  $("safety-reason").textContent = (s.safety && s.safety.reason) || "";
  const mb = $("mode-badge");
  mb.textContent = (s.mode || "—").toUpperCase() + " mode";
  mb.className = "mode-badge mode-" + s.mode;
  document.body.classList.toggle("estopped", !!s.estopped);
  gate("grip-close", s, "gripper");
  gate("grip-open", s, "gripper");
  $("arm").textContent = s.estopped ? "Re-arm (clears E-STOP)" : safety === "fault" ? "Re-arm (clears fault)" : s.armed ? "Armed" : "Arm";
  gate("arm", s, "arm");
  if (safety === "fault") $("arm").disabled = false;
  $("arm").classList.toggle("primary", !s.armed || !!s.estopped);
  gate("disarm", s, "disarm");
  const rec = s.recording;
  const rs = $("rec-state");
  const saving = s.saving || state.stopping;
  if (saving) {
    const since = s.saving ? (Date.now() / 1000 - s.saving.since_wall_s) : (performance.now() - state.stopping.since) / 1000;
    rs.textContent = `saving episode ${saving.episode_index}… ${fmt(Math.max(0, since), 0)} s (writing the videos)`;
    rs.className = "saving";
  } else if (rec) {
    // Two clocks: the recorded time is frames / 30 fps (how the episode plays back; the simulated
    // world's time), the wall time is how long it has been open. They differ when the simulator runs
    // slower than real time on a busy machine (the real-time factor in Health).
    rs.textContent = `● REC episode ${rec.episode_index} — ${rec.frames} frames = ${fmt(rec.recorded_s, 1)} s recorded ` +
      `(dataset clock) · ${fmt(rec.wall_elapsed_s, 1)} s wall`;
    rs.className = "on";
  } else {
    rs.textContent = "not recording";
    rs.className = "";
  }
  gate("rec-start", s, "record");
  gate("rec-stop", s, "stop");
  gate("rec-discard", s, "stop");
  gate("reset", s, "reset");
  gate("scripted", s, "scripted");
  const leaderWhy = refusal(s, "leader");
  for (const input of document.querySelectorAll("#leader-sliders input")) input.disabled = !!leaderWhy;
  $("leader-sliders").title = leaderWhy;
  const rtf = s.sim && s.sim.real_time_factor;
  $("sim-rtf").textContent = rtf === null || rtf === undefined ? "—" : `${fmt(rtf, 2)}× real time` + (rtf < 0.9 ? " (slower than real time: the machine is busy)" : "");
  const prev = Number($("ep-count").textContent);
  $("ep-count").textContent = String(s.episodes_saved);
  if (s.episodes_saved !== prev) loadEpisodes();
  const sc = s.scripted;
  $("scripted-state").textContent = sc ? `scripted operator: ${sc.phase}` :
    (s.last_scripted ? `last run: ${s.last_scripted.finished ? "finished" : "stopped"}${s.last_scripted.outcome ? " (" + s.last_scripted.outcome + ")" : ""}` : "");
  if (s.devices) {
    const faulted = Object.entries(s.devices).filter(([, d]) => d.fault);
    $("devices").innerHTML = Object.entries(s.devices).map(([n, d]) =>
      `<span class="${d.connected && !d.fault ? "ok" : "bad"}" data-testid="device-${n}" title="${escapeHtml(JSON.stringify(d))}">${n}${d.backend && d.backend !== "sim" ? " (" + escapeHtml(d.backend) + ")" : ""}</span>`).join("") +
      (faulted.length ? `<div class="errors">${faulted.map(([n, d]) => escapeHtml(n + ": " + d.fault)).join("<br>")}</div><button id="reconnect" data-testid="reconnect">Reconnect</button>` : "");
    if (faulted.length) $("reconnect").onclick = () => api("POST", "/session/reconnect").then(() => toast("devices reconnected; arm to resume")).catch(() => {});
  }
  const errs = (s.errors || []).slice(-3);
  if (s.loop && s.loop.error) errs.push("control loop: " + s.loop.error);
  $("errors").textContent = errs.join("\n");
}

function escapeHtml(t) { return t.replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c])); }

// --- plots ------------------------------------------------------------------------------------

function drawFn() {
  const cv = $("fn-plot"), g = cv.getContext("2d");
  const W = cv.width, H = cv.height, pad = 28;
  g.clearRect(0, 0, W, H);
  const th = state.thresholds, S = state.samples;
  const yMax = Math.max(5, ...S.map((p) => Math.max(p.l || 0, p.r || 0))) * 1.05;
  const t1 = S.length ? S[S.length - 1].t : 0, t0 = t1 - HISTORY_S;
  const X = (t) => pad + ((t - t0) / HISTORY_S) * (W - pad - 4);
  const Y = (v) => H - pad + 4 - (v / yMax) * (H - pad - 8);
  g.fillStyle = "#8a94a3"; g.font = "11px sans-serif";
  for (let v = 0; v <= yMax; v += 1) { g.fillText(String(v), 4, Y(v) + 4); g.fillRect(pad, Y(v), W - pad, 0.3); }
  if (th) {
    g.fillStyle = "rgba(62,207,122,0.15)";
    g.fillRect(pad, Y(th.band_high), W - pad, Y(th.band_low) - Y(th.band_high));
    g.strokeStyle = "#3ecf7a"; g.setLineDash([4, 4]); line(g, pad, Y(th.band_target), W, Y(th.band_target));
    g.strokeStyle = "#ff5a5a"; g.setLineDash([6, 3]); line(g, pad, Y(th.onset_fn), W, Y(th.onset_fn));
    g.setLineDash([]);
  }
  g.strokeStyle = "#e25bff";
  for (const p of S) if (p.slip) line(g, X(p.t), pad / 2, X(p.t), H - pad);
  series(g, S, X, Y, "l", "#4aa3ff", 1.5);
  series(g, S, X, Y, "r", "#ffb347", 1.5);
  series(g, S, X, Y, "m", "#ffffff", 2.5);
  g.fillStyle = "#8a94a3"; g.fillText(`last ${HISTORY_S} s`, W - 70, H - 8);
}

function line(g, x0, y0, x1, y1) { g.beginPath(); g.moveTo(x0, y0); g.lineTo(x1, y1); g.stroke(); }

function series(g, S, X, Y, key, color, width) {
  g.strokeStyle = color; g.lineWidth = width; g.beginPath();
  let pen = false;
  for (const p of S) {
    const v = p[key];
    if (v === null || v === undefined) { pen = false; continue; }
    if (pen) g.lineTo(X(p.t), Y(v)); else { g.moveTo(X(p.t), Y(v)); pen = true; }
  }
  g.stroke(); g.lineWidth = 1;
}

function drawCop() {
  const cv = $("cop-map"), g = cv.getContext("2d"), s = state.latest;
  g.clearRect(0, 0, cv.width, cv.height);
  const w = 130, h = 130;
  ["left", "right"].forEach((side, i) => {
    const x0 = 10 + i * (w + 20), y0 = 20;
    g.strokeStyle = "#8a94a3"; g.strokeRect(x0, y0, w, h);
    g.fillStyle = "#8a94a3"; g.font = "11px sans-serif"; g.fillText(side, x0, 14);
    if (!s) return;
    const area = s.contact_area[side] || 0;
    const [cx, cy] = s.cop[side].map((v) => v || 0);
    const px = x0 + w / 2 + (cx * w) / 2, py = y0 + h / 2 + (cy * h) / 2;
    if (area > 0) {
      g.fillStyle = s.slip[side] ? "#e25bff" : "#3ecf7a";
      g.beginPath(); g.arc(px, py, 4 + 30 * Math.sqrt(area), 0, 2 * Math.PI); g.globalAlpha = 0.35; g.fill(); g.globalAlpha = 1;
      g.beginPath(); g.arc(px, py, 3, 0, 2 * Math.PI); g.fill();
      const [sx, sy] = s.shear[side].map((v) => v || 0);
      g.strokeStyle = "#ffb347"; g.lineWidth = 2; line(g, px, py, px + sx * 12, py + sy * 12); g.lineWidth = 1;
    }
  });
}

function frameLoop() { drawFn(); drawCop(); requestAnimationFrame(frameLoop); }

// --- video ------------------------------------------------------------------------------------

const STREAMS = ["front", "wrist", "tactile_left", "tactile_right", "tactile_diff"];

function connectVideo() {
  const q = "streams=" + STREAMS.join(",");
  const ws = new WebSocket(wsBase + "/ws/video?" + q);
  ws.binaryType = "arraybuffer";
  const busy = {};
  ws.onmessage = (ev) => {
    const buf = ev.data, n = new DataView(buf).getUint32(0, true);
    const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
    const name = header.stream;
    const v = state.video[name] || (state.video[name] = { arrivals: [], latencyMs: 0 });
    v.arrivals.push(performance.now());
    v.latencyMs = 1000 * (Date.now() / 1000 - header.t_encoded_wall_s);
    if (busy[name]) return;     // still decoding the previous frame: drop this one (latest wins)
    busy[name] = true;
    createImageBitmap(new Blob([new Uint8Array(buf, 4 + n)], { type: "image/jpeg" })).then((bmp) => {
      const cv = $("cam-" + name);
      cv.getContext("2d").drawImage(bmp, 0, 0, cv.width, cv.height);
      bmp.close();
      busy[name] = false;
    }, () => { busy[name] = false; });
  };
  ws.onclose = () => setTimeout(connectVideo, 1000);
}

// Frames received per stream over the last VIDEO_WINDOW_S of wall time: (n - 1) intervals over the span
// between the first and last arrival, "—" with fewer than two frames or under a second of span.
function videoRate(arrivals, nowMs) {
  while (arrivals.length && arrivals[0] < nowMs - 1000 * VIDEO_WINDOW_S) arrivals.shift();
  if (arrivals.length < 2) return null;
  const spanS = (arrivals[arrivals.length - 1] - arrivals[0]) / 1000;
  if (spanS < 1) return null;
  // A stream that stopped: its last frame is old, count the gap since then too.
  return (arrivals.length - 1) / Math.max(spanS, (nowMs - arrivals[0]) / 1000);
}

function renderVideoStats() {
  const nowMs = performance.now();
  const parts = STREAMS.map((name) => {
    const v = state.video[name];
    const rate = v ? videoRate(v.arrivals, nowMs) : null;
    return `${name} ${rate === null ? "—" : fmt(rate, 0) + " fps"}`;
  });
  $("video-stats").textContent = parts.join(", ");
}

// --- controls ---------------------------------------------------------------------------------

const JOINTS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll"];
let leader = null;
let leaderTimer = null;

function buildSliders(pose) {
  leader = pose;
  const box = $("leader-sliders");
  box.innerHTML = "";
  JOINTS.forEach((name, i) => box.appendChild(slider(name, -3.14, 3.14, 0.01, pose.joints_rad[i], (v) => { leader.joints_rad[i] = v; })));
  box.appendChild(slider("gripper %", 0, 100, 1, pose.gripper_pct, (v) => { leader.gripper_pct = v; }));
}

function slider(label, min, max, step, value, onInput) {
  const row = document.createElement("div");
  row.className = "slider";
  row.innerHTML = `<span>${label}</span><input type="range" min="${min}" max="${max}" step="${step}" value="${value}"><span>${fmt(value, 2)}</span>`;
  const input = row.querySelector("input"), out = row.lastChild;
  input.addEventListener("input", () => { onInput(Number(input.value)); out.textContent = fmt(input.value, 2); sendLeader(); });
  row.sync = (v) => { input.value = v; out.textContent = fmt(v, 2); };
  return row;
}

function sendLeader() {
  if (state.session && refusal(state.session, "leader")) return;   // refused anyway; the tooltip says why
  if (leaderTimer) return;      // at most ~20 updates per second
  leaderTimer = setTimeout(() => {
    leaderTimer = null;
    api("PUT", "/sim/leader", { joints_rad: leader.joints_rad, gripper_pct: leader.gripper_pct }).catch(() => {});
  }, 50);
}

const KEYS = { a: [0, 0.03], d: [0, -0.03], w: [1, 0.03], s: [1, -0.03], i: [2, 0.03], k: [2, -0.03],
  j: [3, 0.03], l: [3, -0.03], u: [4, 0.05], m: [4, -0.05], q: [5, -5], e: [5, 5] };

function onKey(ev) {
  if (ev.target.tagName === "INPUT" && ev.target.type === "text") return;
  const k = ev.key.toLowerCase();
  if (k === " ") { ev.preventDefault(); estop(); return; }
  if (k === "c") return press("close");
  if (k === "o") return press("open");
  if (k === "r" && !ev.ctrlKey) return startRecording();
  if (ev.shiftKey && k === "s") return stopAndSave();
  if (KEYS[k] && leader && state.session && !state.session.scripted) {
    const [i, d] = KEYS[k];
    if (i < 5) leader.joints_rad[i] = Math.max(-3.14, Math.min(3.14, leader.joints_rad[i] + d));
    else leader.gripper_pct = Math.max(0, Math.min(100, leader.gripper_pct + d));
    const rows = $("leader-sliders").children;
    rows[i].sync(i < 5 ? leader.joints_rad[i] : leader.gripper_pct);
    sendLeader();
  }
}

function press(dir) { return api("POST", "/gripper/" + dir, { steps: 1 }).catch(() => {}); }
function estop() { return api("POST", "/session/estop").then(() => toast("EMERGENCY STOP latched — press Re-arm to resume", true)).catch(() => {}); }
function stopAndSave() {
  const rec = state.session && state.session.recording;
  if (!rec || state.stopping) return Promise.resolve();
  state.stopping = { episode_index: rec.episode_index, since: performance.now() };
  applySession(state.session);
  return api("POST", "/recording/stop").then((r) => {
    const e = r.episode;
    toast(`saved episode ${e.episode_index}: ${e.frames} frames = ${fmt(e.duration_s, 2)} s recorded (dataset clock), ` +
      `${fmt(e.wall_duration_s, 1)} s wall`);
  }).catch(() => {}).finally(() => { state.stopping = null; if (state.session) applySession(state.session); });
}

function startRecording() {
  return api("POST", "/recording/start", { task: $("task").value }).then((r) => toast(`recording episode ${r.episode_index}`)).catch(() => {});
}

async function loadEpisodes() {
  const data = await api("GET", "/episodes").catch(() => null);
  if (!data) return;
  const body = $("episode-table").querySelector("tbody");
  // Deleted episodes (in the trash, or pending) are listed in the Trash view; purged ones nowhere.
  const live = data.episodes.filter((e) => e.status === "active" && !e.in_trash && e.dataset_id !== null);
  body.innerHTML = live.map((e) => `<tr data-episode="${e.episode_index}"><td>${e.episode_index}</td><td>${e.mode}</td>` +
    `<td>${escapeHtml(e.object)}</td><td>${e.length_frames}</td><td>${e.duration_s === null || e.duration_s === undefined ? "—" : fmt(e.duration_s, 2) + " s"}</td>` +
    `<td>${e.suggested_outcome || "—"}</td><td>${escapeHtml(e.task)}</td>` +
    `<td><button class="small" data-delete="${e.id}" title="move to the trash (Restore brings it back)">delete</button></td></tr>`).join("");
  for (const b of body.querySelectorAll("button[data-delete]")) b.onclick = () => deleteEpisode(Number(b.dataset.delete));
  const sel = $("trash-dataset");
  const known = new Map(data.episodes.filter((e) => e.dataset_id !== null).map((e) => [e.dataset_id, e.dataset_name]));
  const chosen = sel.value;
  sel.innerHTML = [...known].map(([id, name]) => `<option value="${id}">${escapeHtml(name)} (#${id})</option>`).join("");
  if (chosen && known.has(Number(chosen))) sel.value = chosen;
  if (state.trashShown) loadTrash();
}

function deleteEpisode(id) {
  return api("POST", `/episodes/${id}/delete`, { reason: "deleted from the console" }).then((r) => {
    toast(r.removed_from_dataset ? `episode ${r.episode_index} moved to the trash` :
      `episode ${r.episode_index} deleted: it leaves the dataset when the episode being recorded is saved`);
    loadEpisodes();
  }).catch(() => {});
}

async function loadTrash() {
  const id = $("trash-dataset").value;
  if (!id) return;
  state.trashShown = true;
  const data = await api("GET", `/datasets/${id}/trash`).catch(() => null);
  if (!data) return;
  $("trash-count").textContent = data.count ? `${data.count} deleted episode(s)` : "the trash is empty";
  $("empty-trash").hidden = !(state.roles.includes("admin") && data.count);
  const body = $("trash-table").querySelector("tbody");
  body.innerHTML = data.episodes.map((e) => `<tr data-trashed="${e.id}"><td>${e.deleted_from_index ?? "—"}</td><td>${e.mode}</td>` +
    `<td>${e.length_frames}</td><td>${escapeHtml(e.task)}</td><td>${e.labels}</td><td>${e.pending ? "pending" : "in trash"}</td>` +
    `<td><button class="small" data-restore="${e.id}">restore</button></td></tr>`).join("");
  for (const b of body.querySelectorAll("button[data-restore]")) {
    b.onclick = () => api("POST", `/episodes/${b.dataset.restore}/restore`).then((r) => {
      toast(r.detail); loadEpisodes(); loadTrash();
    }).catch(() => {});
  }
}

function emptyTrash() {
  const id = $("trash-dataset").value;
  if (!id || !confirm("Delete every episode in this trash FOR GOOD? This cannot be undone.")) return;
  return api("POST", `/datasets/${id}/purge`).then((r) => { toast(r.summary); loadTrash(); }).catch(() => {});
}

// --- 3D view (viser on its own loopback-only port, embedded in an iframe on demand) -----------------

const LOOPBACK = ["127.0.0.1", "localhost", "[::1]"];

// The renderer behind WebGL, or null without WebGL. Software rasterizers (SwiftShader, llvmpipe) draw
// viser's scene on the CPU: measured on a 2-core machine, that stalled this page's main thread for up to
// 55 s, so the view then loads only when asked for.
function webglRenderer() {
  try {
    const gl = document.createElement("canvas").getContext("webgl");
    if (!gl) return null;
    const ext = gl.getExtension("WEBGL_debug_renderer_info");
    const name = String(gl.getParameter(ext ? ext.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
    const lose = gl.getExtension("WEBGL_lose_context");
    if (lose) lose.loseContext();
    return name;
  } catch (e) { return null; }
}

const SOFTWARE_GL = /swiftshader|llvmpipe|softpipe|software|basic render/i;

// The iframe's address: the other loopback name than the page's own (127.0.0.1 <-> localhost), so the
// browser treats it as another site and runs it in its own process (site isolation): the 3D view's
// rendering cannot block this page's main thread.
// With a software renderer the scene is drawn at half resolution (viser's fixedDpr): a quarter of the
// pixels for the CPU to rasterize on every scene update.
function viewerUrl(port, software) {
  const other = location.hostname === "localhost" ? "127.0.0.1" : "localhost";
  return `http://${other}:${port}/` + (software ? "?fixedDpr=0.5" : "");
}

const viewer3d = { info: null, loaded: false, software: false };

function setupViewer(v) {
  viewer3d.info = v;
  const note = $("view3d-note");
  if (!v.enabled || !v.running) {
    note.textContent = v.enabled
      ? `3D view did not start: ${v.error || "unknown reason"}`
      : "3D view disabled on this server (start it with `reflex-station serve --viewer-port N`; 0 disables it)";
    $("view3d-box").classList.add("disabled");
    return;
  }
  const link = $("view3d-link");
  link.href = `http://${LOOPBACK.includes(location.hostname) ? location.hostname : "127.0.0.1"}:${v.port}/`;
  link.hidden = false;
  // viser has no authentication, so it listens on 127.0.0.1 only: reachable from the station computer.
  if (!LOOPBACK.includes(location.hostname)) {
    note.textContent = `3D view is served on the station computer only (${v.url}); open it there or through an SSH tunnel`;
    return;
  }
  const renderer = webglRenderer();
  const software = renderer === null || SOFTWARE_GL.test(renderer);
  viewer3d.software = software;
  $("view3d-show").hidden = false;
  $("view3d-show").onclick = showViewer;
  $("view3d-hide").onclick = hideViewer;
  if (software) {
    note.textContent = renderer === null
      ? "This browser has no WebGL; the 3D view may not draw. "
      : `This browser draws WebGL in software (${renderer}), which makes the 3D view slow and the machine busy; it loads only when you ask. `;
    $("view3d-box").classList.add("collapsed");
  } else {
    showViewer();
  }
}

function showViewer() {
  const v = viewer3d.info;
  if (!v || viewer3d.loaded) return;
  const frame = document.createElement("iframe");
  frame.src = viewerUrl(v.port, viewer3d.software);
  frame.title = "3D view of the arm and cup";
  frame.id = "view3d-frame";
  $("view3d").replaceChildren(frame);
  $("view3d-box").classList.remove("collapsed");
  $("view3d-hide").hidden = false;
  viewer3d.loaded = true;
}

function hideViewer() {
  const note = document.createElement("span");
  note.id = "view3d-note";
  note.textContent = "3D view hidden. ";
  const button = document.createElement("button");
  button.id = "view3d-show";
  button.className = "primary";
  button.dataset.testid = "view3d-show";
  button.textContent = "Show 3D view";
  button.onclick = showViewer;
  $("view3d").replaceChildren(note, button);
  $("view3d-box").classList.add("collapsed");
  $("view3d-hide").hidden = true;
  viewer3d.loaded = false;
}

async function init() {
  const st = await api("GET", "/status");
  $("user").textContent = `${st.user.name} (${st.user.role}${st.user.local ? ", local session" : ""})`;
  state.roles = st.user.roles || [st.user.role];
  $("object").innerHTML = st.objects.map((o) => `<option ${st.scene && st.scene.object === o ? "selected" : ""}>${o}</option>`).join("");
  if (st.scene) $("disturbance").checked = st.scene.disturbance;
  for (const b of document.querySelectorAll("#mode-switch button")) {
    b.addEventListener("click", () => api("POST", "/session/mode", { mode: b.dataset.mode }).catch(() => {}));
  }
  $("arm").onclick = () => api("POST", "/session/arm").then(() => api("GET", "/sim/leader").then(buildSliders)).catch(() => {});
  $("disarm").onclick = () => api("POST", "/session/disarm").catch(() => {});
  $("estop").onclick = estop;
  $("grip-close").onclick = () => press("close");
  $("grip-open").onclick = () => press("open");
  $("rec-start").onclick = startRecording;
  $("rec-stop").onclick = stopAndSave;
  $("rec-discard").onclick = () => api("POST", "/recording/discard").then(() => toast("episode discarded")).catch(() => {});
  $("reset").onclick = () => api("POST", "/sim/reset", { object: $("object").value, disturbance: $("disturbance").checked })
    .then(() => api("GET", "/sim/leader").then(buildSliders)).catch(() => {});
  $("scripted").onclick = () => api("POST", "/sim/scripted", { record: $("scripted-record").checked, task: $("task").value })
    .then(() => toast("scripted operator running")).catch(() => {});
  $("refresh-episodes").onclick = loadEpisodes;
  $("refresh-trash").onclick = loadTrash;
  $("trash-dataset").onchange = () => { if (state.trashShown) loadTrash(); };
  $("empty-trash").onclick = emptyTrash;
  document.addEventListener("keydown", onKey);
  buildSliders(await api("GET", "/sim/leader"));
  loadEpisodes();
  api("GET", "/viewer").then(setupViewer).catch(() => { $("view3d-note").textContent = "3D view unavailable"; });
  connectTelemetry();
  connectVideo();
  setInterval(() => { renderConnection(); renderVideoStats(); renderLatency(); }, 500);
  requestAnimationFrame(frameLoop);
}

init().catch((e) => toast("console start failed: " + e.message, true));
