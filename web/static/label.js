// Reflex Station labeling page: plain JavaScript, no build step, no external libraries.
//
// Blind by design: the page only ever receives an opaque episode handle, the frame count, the fps and
// the camera videos (see server/api/labeling.py); it never shows other labels or the consensus.
//
// Synchronized playback: the first camera is the master clock. Every camera plays at the same rate;
// on each presented master frame (requestVideoFrameCallback, with a requestAnimationFrame fallback) a
// follower drifting more than DRIFT_FRAMES frames is re-seeked to the master's time. Paused, every
// step/scrub seeks all cameras to the middle of the target frame, so they show the same frame index.
// Episode time t (0 .. length/fps) maps to currentTime = from_s + t of each file (a file may hold a
// longer recording; the server gives each camera's bounds).
"use strict";

const SPEEDS = [0.25, 0.5, 1, 1.5, 2, 4];
const DRIFT_FRAMES = 1.5;


const st = {
  me: null,
  ep: null,            // the blind episode view
  choice: null,        // "stable" | "loose" | "drop"
  cams: [],            // [{name, el, from, to}]
  playing: false,
  rate: 1,
  frame: 0,
  mine: [],
  busy: false,
};
// Measurements the browser test reads (time to first frame, sync drift).
window.labelStats = { timing: {}, maxDriftFrames: 0, resyncs: 0, episodesLoaded: 0 };

// JSON of the response (null when it has none); errors arrive as ApiError (common.js).
async function api(method, path, body) {
  const res = await apiFetch(method, path, body);
  try { return await res.json(); } catch (e) { return null; }
}

// --- sign-in -----------------------------------------------------------------------------------------

function showSignin(reason) {
  $("work").hidden = true;
  $("signin").hidden = false;
  $("sign-out").hidden = true;
  $("who").textContent = "";
  $("signin-error").textContent = reason || "";
  $("token-input").focus();
}

async function start() {
  try {
    st.me = await api("GET", "/label/me");
  } catch (e) {
    showSignin(e.status === 401 || e.status === 403 ? e.message : "cannot reach the server: " + e.message);
    return;
  }
  $("signin").hidden = true;
  $("work").hidden = false;
  $("sign-out").hidden = false;
  $("who").textContent = "annotator: " + st.me.annotator;
  renderDefinitions(st.me.definitions);
  renderShortcuts(st.me.shortcuts);
  await refreshMine();
  await loadNext();
}

$("signin-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const token = $("token-input").value.trim();
  $("token-input").value = "";
  try { await signIn({ token }); } catch (e) { showSignin(e.message); return; }
  start();
});

$("sign-out").addEventListener("click", async () => {
  await signOut();
  stopVideos();
  showSignin("signed out");
});

// --- definitions, shortcuts, own labels ----------------------------------------------------------------

function renderDefinitions(defs) {
  $("def-scope").textContent = defs.scope;
  const dl = $("definitions");
  dl.innerHTML = "";
  for (const d of defs.labels) {
    const dt = document.createElement("dt");
    dt.textContent = d.label + "  (" + d.keys.join(" / ") + ")";
    dt.className = "def-" + d.label;
    const dd = document.createElement("dd");
    dd.textContent = d.definition;
    dl.append(dt, dd);
  }
  const dt = document.createElement("dt");
  dt.textContent = "deformation flag  (" + defs.deformation.keys.join(" / ") + ")";
  const dd = document.createElement("dd");
  dd.textContent = defs.deformation.definition;
  dl.append(dt, dd);
  $("def-source").textContent = "Source: " + defs.source + ".";
}

function renderShortcuts(keys) {
  const body = $("shortcuts").querySelector("tbody");
  body.innerHTML = "";
  for (const k of keys) {
    const tr = document.createElement("tr");
    const a = document.createElement("td"); a.textContent = k.keys;
    const b = document.createElement("td"); b.textContent = k.action;
    tr.append(a, b);
    body.append(tr);
  }
}

async function refreshMine() {
  const data = await api("GET", "/label/mine");
  st.mine = data.own_labels;
  const body = $("mine").querySelector("tbody");
  body.innerHTML = "";
  for (const m of st.mine) {
    const tr = document.createElement("tr");
    tr.dataset.handle = m.handle;
    const cells = [m.handle.slice(0, 6), m.label, m.deformation ? "yes" : "", String(m.revision)];
    for (const c of cells) { const td = document.createElement("td"); td.textContent = c; tr.append(td); }
    const td = document.createElement("td");
    if (m.editable) {
      const b = document.createElement("button");
      b.className = "small"; b.textContent = "change";
      b.addEventListener("click", () => openEpisode(m.handle));
      td.append(b);
    } else {
      td.textContent = "locked"; td.className = "muted";
    }
    tr.append(td);
    body.append(tr);
  }
}

// --- episodes ----------------------------------------------------------------------------------------

async function loadNext() {
  const data = await api("GET", "/label/next");
  $("remaining").textContent = data.remaining + " to label";
  if (data.done) {
    stopVideos();
    st.ep = null;
    $("done").hidden = false;
    $("player").hidden = true;
    setChoice(null);
    // Nothing of the last episode stays on screen: its note and deformation tick belonged to it.
    $("deformation").checked = false;
    $("note").value = "";
    $("status").textContent = "";
    $("episode-tag").textContent = "";
    updateSubmit();
    return;
  }
  $("done").hidden = true;
  $("player").hidden = false;
  showEpisode(data.episode);
}

async function openEpisode(handle) {
  try {
    const view = await api("GET", "/label/episodes/" + handle);
    $("done").hidden = true;
    $("player").hidden = false;
    showEpisode(view);
  } catch (e) {
    toast(e.message, true);
  }
}

function showEpisode(view) {
  st.ep = view;
  const mine = view.mine;
  setChoice(mine ? mine.label : null);
  $("deformation").checked = mine ? mine.deformation : false;
  $("note").value = mine ? mine.note : "";
  $("episode-tag").textContent = "· episode " + view.handle.slice(0, 6) + (mine ? " · your label (rev. " + mine.revision + ")" : "");
  $("status").textContent = view.editable ? "" : "locked: this outcome is final";
  setupVideos(view);
  updateSubmit();
  window.labelStats.episodesLoaded += 1;
}

function setChoice(label) {
  st.choice = label;
  for (const b of $("choices").querySelectorAll("button")) b.classList.toggle("on", b.dataset.label === label);
  updateSubmit();
}

function updateSubmit() {
  $("submit").disabled = !(st.ep && st.choice && st.ep.editable) || st.busy;
  $("skip").disabled = !st.ep || st.busy;
}

async function submit() {
  if ($("submit").disabled) {
    if (st.ep && !st.choice) toast("choose stable, loose or drop first (1/2/3)", true);
    return;
  }
  st.busy = true; updateSubmit();
  const handle = st.ep.handle;
  try {
    const res = await api("PUT", "/label/episodes/" + handle + "/label", {
      label: st.choice, deformation: $("deformation").checked, note: $("note").value,
    });
    const saved = (res.created ? "saved " : "changed to ") + res.label +
      (res.deformation ? " + deformation" : "") + " (revision " + res.revision + ")";
    toast("label " + saved);
    await refreshMine();
    await loadNext();
    $("status").textContent = "previous episode: " + saved;
  } catch (e) {
    $("status").textContent = "not saved: " + e.message;
    toast(e.message, true);
  } finally {
    st.busy = false; updateSubmit();
  }
}

async function skip() {
  if (!st.ep || st.busy) return;
  st.busy = true; updateSubmit();
  try {
    if (!st.ep.mine) await api("POST", "/label/episodes/" + st.ep.handle + "/skip");
    await loadNext();
  } catch (e) {
    toast(e.message, true);
  } finally {
    st.busy = false; updateSubmit();
  }
}

// --- synchronized players --------------------------------------------------------------------------------

function stopVideos() {
  for (const c of st.cams) { c.el.pause(); c.el.removeAttribute("src"); c.el.load(); }
  st.cams = [];
  st.playing = false;
  updatePlayButton();
}

function setupVideos(view) {
  stopVideos();
  const box = $("videos");
  box.innerHTML = "";
  st.frame = 0;
  const scrub = $("scrub");
  scrub.max = String(Math.max(0, view.length_frames - 1));
  scrub.value = "0";
  const timing = {};
  window.labelStats.timing = timing;
  for (const [name, v] of Object.entries(view.videos)) {
    const fig = document.createElement("figure");
    const cap = document.createElement("figcaption");
    cap.textContent = name.charAt(0).toUpperCase() + name.slice(1) + " camera";
    const el = document.createElement("video");
    el.id = "video-" + name;
    el.muted = true; el.playsInline = true; el.preload = "auto";
    el.disablePictureInPicture = true;
    const cam = { name, el, from: v.from_s, to: v.to_s, ready: false };
    const t0 = performance.now();
    timing[name] = { episode: view.handle };
    el.addEventListener("loadedmetadata", () => {
      timing[name].metadata_ms = performance.now() - t0;
      el.playbackRate = st.rate;
      el.currentTime = cam.from + 0.5 / view.fps;
    }, { once: true });
    el.addEventListener("loadeddata", () => { timing[name].loaded_ms = performance.now() - t0; }, { once: true });
    el.addEventListener("seeked", () => {
      if (!cam.ready) {
        cam.ready = true;
        timing[name].first_frame_ms = performance.now() - t0;
        updateVideoStatus();
      }
    });
    el.addEventListener("error", () => {
      const err = el.error;
      $("video-status").textContent = name + " video cannot play here: " + (err ? err.code + " " + err.message : "unknown error");
    });
    el.addEventListener("ended", onEnded);
    el.src = v.url;
    fig.append(el, cap);
    box.append(fig);
    st.cams.push(cam);
  }
  updateFrameInfo();
  updatePlayButton();
  scheduleFrameCallback();
}

function updateVideoStatus() {
  const t = window.labelStats.timing;
  const parts = Object.entries(t).filter(([, v]) => v.first_frame_ms !== undefined)
    .map(([k, v]) => k + " " + Math.round(v.first_frame_ms) + " ms");
  $("video-status").textContent = parts.length ? "first frame: " + parts.join(", ") : "";
}

function fps() { return st.ep ? st.ep.fps : 30; }
function duration() { return st.ep ? st.ep.length_frames / st.ep.fps : 0; }
function master() { return st.cams[0]; }
function episodeTime(cam) { return cam.el.currentTime - cam.from; }

function frameOf(t) {
  const n = st.ep ? st.ep.length_frames : 0;
  return Math.max(0, Math.min(n - 1, Math.floor(t * fps() + 1e-6)));
}

function seekFrame(k) {
  if (!st.ep || !st.cams.length) return;
  const n = st.ep.length_frames;
  k = Math.max(0, Math.min(n - 1, k));
  st.frame = k;
  const t = (k + 0.5) / fps();   // the middle of the frame: robust to rounding in every decoder
  for (const c of st.cams) c.el.currentTime = c.from + t;
  $("scrub").value = String(k);
  updateFrameInfo();
}

function pause() {
  for (const c of st.cams) c.el.pause();
  st.playing = false;
  const m = master();
  if (m) seekFrame(frameOf(episodeTime(m)));   // line every camera up on the shown frame
  updatePlayButton();
}

async function play() {
  if (!st.cams.length) return;
  if (st.frame >= st.ep.length_frames - 1) seekFrame(0);
  st.playing = true;
  for (const c of st.cams) c.el.playbackRate = st.rate;
  updatePlayButton();
  try {
    await Promise.all(st.cams.map((c) => c.el.play()));
  } catch (e) {
    st.playing = false;
    updatePlayButton();
    toast("playback failed: " + e.message, true);
  }
  scheduleFrameCallback();
}

function togglePlay() { if (st.playing) pause(); else play(); }

function onEnded() {
  if (!st.playing) return;
  if ($("loop").checked) { seekFrame(0); play(); } else { pause(); seekFrame(st.ep.length_frames - 1); }
}

function setRate(r) {
  st.rate = r;
  $("speed").value = String(r);
  for (const c of st.cams) c.el.playbackRate = r;
}

function stepRate(dir) {
  const i = SPEEDS.indexOf(st.rate);
  const j = Math.max(0, Math.min(SPEEDS.length - 1, (i < 0 ? 2 : i) + dir));
  setRate(SPEEDS[j]);
  toast("speed " + SPEEDS[j] + "×");
}

// Called once per presented master frame while playing: follow, loop, update the transport.
function onMasterFrame() {
  const m = master();
  if (!m || !st.ep) return;
  if (st.playing) {
    const t = episodeTime(m);
    const end = duration();
    if (t >= end - 0.5 / fps()) {
      if ($("loop").checked) { seekFrame(0); play(); return; }
      pause(); seekFrame(st.ep.length_frames - 1); return;
    }
    for (const c of st.cams.slice(1)) {
      const drift = Math.abs(episodeTime(c) - t) * fps();
      window.labelStats.maxDriftFrames = Math.max(window.labelStats.maxDriftFrames, drift);
      if (drift > DRIFT_FRAMES) { c.el.currentTime = c.from + t; window.labelStats.resyncs += 1; }
      if (c.el.paused) c.el.play().catch(() => {});
    }
    st.frame = frameOf(t);
    $("scrub").value = String(st.frame);
    updateFrameInfo();
  }
  scheduleFrameCallback();
}

function scheduleFrameCallback() {
  const m = master();
  if (!m || !st.playing || m.scheduled) return;
  m.scheduled = true;
  const cb = () => { m.scheduled = false; onMasterFrame(); };
  if (m.el.requestVideoFrameCallback) m.el.requestVideoFrameCallback(cb);
  else requestAnimationFrame(cb);
}

function updateFrameInfo() {
  const n = st.ep ? st.ep.length_frames : 0;
  const t = st.frame / fps();
  $("frame-info").textContent = "frame " + (st.frame + 1) + " / " + n + "  ·  " + t.toFixed(2) + " / " + duration().toFixed(2) + " s";
}

function updatePlayButton() { $("play").textContent = st.playing ? "❚❚ Pause" : "▶ Play"; }

$("play").addEventListener("click", togglePlay);
$("step-back").addEventListener("click", () => { pause(); seekFrame(st.frame - 1); });
$("step-fwd").addEventListener("click", () => { pause(); seekFrame(st.frame + 1); });
$("scrub").addEventListener("input", () => { if (st.playing) pause(); seekFrame(parseInt($("scrub").value, 10)); });
$("speed").addEventListener("change", () => setRate(parseFloat($("speed").value)));
for (const b of $("choices").querySelectorAll("button")) b.addEventListener("click", () => setChoice(b.dataset.label));
$("submit").addEventListener("click", submit);
$("skip").addEventListener("click", skip);
$("reload").addEventListener("click", loadNext);

// --- keyboard ----------------------------------------------------------------------------------------------

const TEXT_INPUTS = new Set(["text", "password", "search", "number"]);
// A clicked control keeps no focus, so Space/Enter/arrows always reach the shortcuts below.
for (const type of ["click", "change"]) {
  document.addEventListener(type, (ev) => {
    const t = ev.target;
    if (t && (t.tagName === "BUTTON" || t.tagName === "SELECT" || (t.tagName === "INPUT" && !TEXT_INPUTS.has(t.type)))) t.blur();
  });
}

const LABEL_KEYS = { "1": "stable", "s": "stable", "2": "loose", "l": "loose", "3": "drop", "d": "drop" };

document.addEventListener("keydown", (ev) => {
  const t = ev.target;
  const typing = t && (t.tagName === "TEXTAREA" || (t.tagName === "INPUT" && TEXT_INPUTS.has(t.type)));
  if (typing) {
    if (ev.key === "Escape") t.blur();
    else if (ev.key === "Enter" && (ev.ctrlKey || ev.metaKey) && t.id === "note") { ev.preventDefault(); submit(); }
    return;
  }
  if ($("work").hidden || ev.altKey || ev.ctrlKey || ev.metaKey) return;
  const key = ev.key.length === 1 ? ev.key.toLowerCase() : ev.key;
  const jump = ev.shiftKey ? 10 : 1;
  let handled = true;
  if (key in LABEL_KEYS) setChoice(LABEL_KEYS[key]);
  else if (key === " ") togglePlay();
  else if (key === "ArrowRight" || key === ".") { pause(); seekFrame(st.frame + jump); }
  else if (key === "ArrowLeft" || key === ",") { pause(); seekFrame(st.frame - jump); }
  else if (key === "Home") { pause(); seekFrame(0); }
  else if (key === "End") { pause(); seekFrame(Number.MAX_SAFE_INTEGER); }
  else if (key === "[") stepRate(-1);
  else if (key === "]") stepRate(1);
  else if (key === "r") { $("loop").checked = !$("loop").checked; toast("loop " + ($("loop").checked ? "on" : "off")); }
  else if (key === "f") $("deformation").checked = !$("deformation").checked;
  else if (key === "Enter") submit();
  else if (key === "n" || key === "ArrowDown") skip();
  else if (key === "ArrowUp") { const m = st.mine.find((x) => x.editable); if (m) openEpisode(m.handle); }
  else handled = false;
  if (handled) ev.preventDefault();
});

start();
