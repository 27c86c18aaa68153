// Reflex Station jobs page: launch training / export jobs, watch them (table, progress bars, ETA, a
// live loss curve over server-sent events, the log tail), cancel or resume them, open artifacts.
// Plain JavaScript, no build step. Signed in by the HttpOnly session cookie (from /login): REST,
// the EventSource and artifact links all carry it; no token is kept in the page or put in a URL.
"use strict";

const st = { jobs: [], selected: null, points: [], events: null, logTimer: null, sources: null };

function toSignIn() { location.replace("/login?next=" + encodeURIComponent(location.pathname)); }

async function request(method, path, body) {
  try {
    return await apiFetch(method, path, body);
  } catch (e) {
    if (e.status === 401) toSignIn();  // not signed in, or the session ended
    throw e;
  }
}
async function api(method, path, body) { return (await request(method, path, body)).json(); }
function el(tag, text, cls) { const e = document.createElement(tag); if (text !== undefined) e.textContent = text; if (cls) e.className = cls; return e; }

function eta(s) {
  if (s === null || s === undefined) return "—";
  if (s < 90) return Math.round(s) + " s";
  if (s < 5400) return Math.round(s / 60) + " min";
  return (s / 3600).toFixed(1) + " h";
}

// --- sign-in ---------------------------------------------------------------------------------------------

function showRefused(reason) {
  $("work").hidden = true; $("refused").hidden = false;
  $("refused-reason").textContent = reason || "";
}

async function start() {
  let info;
  try {
    info = await api("GET", "/jobs/kinds");
    st.sources = await api("GET", "/jobs/sources");
  } catch (e) {
    if (e.status === 401) return;  // on the way to /login
    showRefused(e.status === 403 ? e.message + " (jobs are for operators and admins)" : "cannot reach the server: " + e.message);
    return;
  }
  try {
    const me = await api("GET", "/auth/me");
    $("who").textContent = me.user.name;
  } catch (e) { /* the name is only shown */ }
  $("refused").hidden = true; $("work").hidden = false; $("sign-out").hidden = false;
  const backend = $("backend");
  backend.innerHTML = "";
  for (const b of info.backends) {
    const o = el("option", b); o.value = b; if (b === info.default_backend) o.selected = true; backend.append(o);
  }
  const kind = $("kind"), known = [...kind.options].map((o) => o.value);
  for (const k of info.kinds) if (!known.includes(k)) { const o = el("option", k); o.value = k; kind.append(o); }
  for (const o of [...kind.options]) if (!info.kinds.includes(o.value)) o.remove();
  fillSources();
  kindChanged();
  await refresh();
}

function fillSources() {
  const sel = $("source");
  sel.innerHTML = "";
  for (const d of st.sources.datasets) {
    const o = el("option", "dataset " + d.name + " (" + d.episodes + " episodes)"); o.value = "d:" + d.name; sel.append(o);
  }
  for (const s of st.sources.selections) {
    const o = el("option", "selection #" + s.id + " (" + s.kind + ", " + s.episodes + " episodes)");
    o.value = "s:" + s.id; sel.append(o);
  }
}

$("sign-out").addEventListener("click", async () => {
  try { await signOut(); } catch (e) { /* signed out either way */ }
  toSignIn();
});

// --- launch ----------------------------------------------------------------------------------------------

function kindChanged() {
  const kind = $("kind").value;
  const exp = kind === "experiment";  // the plan names its own data, sizes and seeds
  for (const e of document.querySelectorAll(".train-only")) e.hidden = kind !== "train";
  for (const e of document.querySelectorAll(".training")) e.hidden = kind === "export" || kind === "evaluate" || exp;
  for (const e of document.querySelectorAll(".seeded")) e.hidden = kind === "export" || exp;
  for (const e of document.querySelectorAll(".eval-only")) e.hidden = kind !== "evaluate";
  for (const e of document.querySelectorAll(".exp-only")) e.hidden = !exp;
  for (const e of document.querySelectorAll(".data")) e.hidden = kind === "evaluate" || exp;
}
$("kind").addEventListener("change", kindChanged);

function launchParams() {
  const kind = $("kind").value, params = {};
  if (kind === "experiment") return { plan: $("plan").value };
  if (kind === "evaluate") {
    const seed = $("seeds").value.split(",")[0].trim();
    return { checkpoint: $("checkpoint").value.trim(), trials: Number($("trials").value), condition: $("condition").value,
             arbiter: $("arbiter").checked, ...(seed ? { seed: Number(seed) } : {}) };
  }
  const src = $("source").value;
  if (src.startsWith("d:")) params.dataset = src.slice(2);
  else if (src.startsWith("s:")) params.selection_id = Number(src.slice(2));
  const variant = $("variant").value;
  if (kind === "export") {
    params.drop_tactile_video = variant !== "tactile-images";
    return params;
  }
  if (kind !== "train" && kind !== "lerobot-train") return { steps: Number($("steps").value) };  // other kinds
  params.variant = variant;
  params.steps = Number($("steps").value);
  const seeds = $("seeds").value.split(",").map((s) => s.trim()).filter((s) => s).map(Number);
  if (kind === "train") {
    params.seeds = seeds;
    params.preset = $("preset").value;
    const overrides = $("overrides").value.split(/\s+/).filter((s) => s);
    if (overrides.length) params.overrides = overrides;
  } else {
    params.seed = seeds[0];
  }
  return params;
}

$("launch-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  $("launch-error").textContent = "";
  try {
    const job = await api("POST", "/jobs", { kind: $("kind").value, params: launchParams(), backend: $("backend").value });
    toast("job #" + job.id + " queued");
    await refresh();
    select(job.id);
  } catch (e) {
    $("launch-error").textContent = e.message;
  }
});

// --- table -----------------------------------------------------------------------------------------------

async function refresh() {
  try {
    st.jobs = (await api("GET", "/jobs?limit=200")).jobs;
  } catch (e) { toast(e.message, true); return; }
  const body = $("jobs-table").querySelector("tbody");
  body.innerHTML = "";
  for (const j of st.jobs) body.append(jobRow(j));
}

function jobRow(j) {
  const tr = el("tr"); tr.dataset.jobId = j.id; tr.dataset.state = j.state;
  if (j.id === st.selected) tr.classList.add("selected");
  const p = j.progress || {};
  const bar = el("progress"); bar.max = 1; bar.value = p.fraction || 0;
  const cells = [el("td", "#" + j.id), el("td", j.kind), el("td", j.state + (j.attempt > 1 ? " (attempt " + j.attempt + ")" : ""), "state state-" + j.state)];
  const barCell = el("td"); barCell.append(bar); cells.push(barCell);
  cells.push(el("td", p.step !== undefined ? p.step + " / " + p.total_steps : "—", "step"));
  cells.push(el("td", j.state === "running" ? eta(p.eta_s) : "—", "eta"));
  cells.push(el("td", j.launched_by), el("td", j.backend), el("td", j.started_at ? j.started_at.slice(11, 19) : "—"));
  const actions = el("td");
  if (j.can_cancel) actions.append(button("Cancel", "cancel", () => act(j.id, "cancel")));
  if (j.can_resume) actions.append(button("Resume", "resume", () => act(j.id, "resume")));
  cells.push(actions);
  for (const c of cells) tr.append(c);
  tr.addEventListener("click", (ev) => { if (ev.target.tagName !== "BUTTON") select(j.id); });
  return tr;
}

function button(text, action, fn) {
  const b = el("button", text, "small"); b.dataset.action = action; b.addEventListener("click", fn); return b;
}

async function act(id, action) {
  try {
    const job = await api("POST", "/jobs/" + id + "/" + action);
    toast("job #" + id + ": " + job.state);
  } catch (e) { toast(e.message, true); }
  await refresh();
  if (st.selected === id) select(id);
}

// --- detail: live progress, loss curve, log, artifacts -----------------------------------------------------

async function select(id) {
  st.selected = id;
  for (const tr of $("jobs-table").querySelectorAll("tbody tr")) tr.classList.toggle("selected", Number(tr.dataset.jobId) === id);
  if (st.events) { st.events.close(); st.events = null; }
  clearInterval(st.logTimer);
  $("detail").hidden = false;
  try {
    st.points = (await api("GET", "/jobs/" + id + "/progress")).points;
  } catch (e) { st.points = []; }
  const job = await api("GET", "/jobs/" + id);
  showJob(job);
  await showLog(id);
  if (job.state === "queued" || job.state === "running") {
    st.events = new EventSource("/api/jobs/" + id + "/events", { withCredentials: true });
    st.events.addEventListener("job", (ev) => onJobEvent(JSON.parse(ev.data)));
    st.events.addEventListener("end", () => { st.events.close(); st.events = null; showLog(id); refresh(); });
    // A refused stream (401: the session ended) closes for good; the REST call then goes to /login.
    st.events.addEventListener("error", () => {
      if (st.events && st.events.readyState === EventSource.CLOSED) { st.events = null; refresh(); }
    });
    st.logTimer = setInterval(() => showLog(id), 2000);
  }
}

function onJobEvent(job) {
  if (job.id !== st.selected) return;
  const p = job.progress;
  const last = st.points[st.points.length - 1];
  if (p && p.metrics && p.metrics.loss !== undefined && (!last || last.step !== p.step || last.seed !== p.seed)) {
    st.points.push({ step: p.step, seed: p.seed, ...p.metrics });
  }
  showJob(job);
  const row = $("jobs-table").querySelector('tr[data-job-id="' + job.id + '"]');
  if (row) row.replaceWith(jobRow(job)); else refresh();
}

function showJob(job) {
  $("detail-title").textContent = "Job #" + job.id + " · " + job.kind + " · " + job.state;
  $("detail-params").textContent = JSON.stringify(job.params);
  $("detail-error").textContent = job.error || "";
  const list = $("artifacts");
  list.innerHTML = "";
  for (const a of job.artifacts) {
    const li = el("li");
    if (job.kind === "experiment" && a.kind === "report") {  // served with its trial videos
      const link = el("a", "report"); link.href = "/reports/" + job.id + "/"; li.append(link);
    } else if (a.run_path && !a.is_dir) {
      const link = el("a", a.label); link.href = "/api/jobs/" + job.id + "/files/" + a.run_path; li.append(link);
    } else if (a.run_path && a.kind === "checkpoint") {
      const link = el("a", a.label); link.href = "/api/jobs/" + job.id + "/files/" + a.run_path + "/model.safetensors";
      li.append(link, el("span", " " + a.path, "muted"));
    } else {
      li.append(el("span", a.kind + ": " + a.label + " "), el("code", a.path));
    }
    list.append(li);
  }
  drawLoss();
}

async function showLog(id) {
  try {
    const log = await api("GET", "/jobs/" + id + "/log?tail_bytes=20000");
    const pre = $("log");
    const atEnd = pre.scrollTop + pre.clientHeight >= pre.scrollHeight - 4;
    pre.textContent = log.text;
    if (atEnd) pre.scrollTop = pre.scrollHeight;
  } catch (e) { /* the job may be gone; the table says so */ }
}

function drawLoss() {
  const canvas = $("loss-plot"), g = canvas.getContext("2d");
  const pts = st.points.filter((p) => typeof p.loss === "number" && isFinite(p.loss));
  canvas.dataset.points = String(pts.length);
  g.clearRect(0, 0, canvas.width, canvas.height);
  if (!pts.length) { g.fillStyle = "#8b949e"; g.fillText("no loss reported yet", 12, 20); return; }
  const seeds = [...new Set(pts.map((p) => p.seed))];
  const maxStep = Math.max(1, ...pts.map((p) => p.step));
  const losses = pts.map((p) => Math.log10(Math.max(p.loss, 1e-9)));
  const lo = Math.min(...losses), hi = Math.max(...losses) + 1e-9;
  const W = canvas.width - 50, H = canvas.height - 30;
  g.strokeStyle = "#30363d"; g.strokeRect(40, 5, W, H);
  g.fillStyle = "#8b949e"; g.fillText("log10 loss " + hi.toFixed(2), 42, 16); g.fillText(lo.toFixed(2), 4, H);
  g.fillText("step " + maxStep, W - 20, H + 22);
  const colors = ["#58a6ff", "#3fb950", "#d29922", "#f85149", "#bc8cff"];
  seeds.forEach((seed, k) => {
    g.strokeStyle = colors[k % colors.length]; g.beginPath();
    pts.filter((p) => p.seed === seed).forEach((p, i) => {
      const x = 40 + (p.step / maxStep) * W, y = 5 + H - ((Math.log10(Math.max(p.loss, 1e-9)) - lo) / (hi - lo)) * H;
      if (i === 0) g.moveTo(x, y); else g.lineTo(x, y);
    });
    g.stroke();
  });
}

setInterval(() => { if (!$("work").hidden) refresh(); }, 3000);
start();
