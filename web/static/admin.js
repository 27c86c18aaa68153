// Reflex Station label administration page: consensus, adjudication, agreement, screening, exports.
// Plain JavaScript, no build step. Admins are not blind: every label and the collection mode show here.
"use strict";

const st = { datasets: [], selected: null, detail: null };

function request(method, path, body) { return apiFetch(method, path, body); }

async function api(method, path, body) { return (await request(method, path, body)).json(); }

function fmt(x, digits = 3) { return x === null || x === undefined ? "—" : Number(x).toFixed(digits); }
function td(text, cls) { const c = document.createElement("td"); c.textContent = text; if (cls) c.className = cls; return c; }
function row(cells) { const tr = document.createElement("tr"); for (const c of cells) tr.append(c); return tr; }
function datasetQuery(prefix = "?") { const d = $("dataset").value; return d ? prefix + "dataset_id=" + d : ""; }

// --- sign-in ---------------------------------------------------------------------------------------------

function showSignin(reason) {
  $("work").hidden = true; $("signin").hidden = false; $("sign-out").hidden = true;
  $("export-csv").disabled = true; $("export-json").disabled = true;
  $("signin-error").textContent = reason || "";
}

async function start() {
  try {
    const data = await api("GET", "/admin/datasets");
    st.datasets = data.datasets;
  } catch (e) {
    showSignin(e.status === 401 || e.status === 403 ? e.message : "cannot reach the server: " + e.message);
    return;
  }
  $("signin").hidden = true; $("work").hidden = false; $("sign-out").hidden = false;
  $("export-csv").disabled = false; $("export-json").disabled = false;
  const sel = $("dataset"), pool = $("screen-dataset");
  const keep = sel.value;
  sel.innerHTML = '<option value="">all datasets</option>';
  pool.innerHTML = "";
  for (const d of st.datasets) {
    // A trash or purge archive row can be looked at, not screened: its episodes left the dataset.
    for (const s of d.kind === "dataset" ? [sel, pool] : [sel]) {
      const o = document.createElement("option");
      o.value = String(d.id); o.textContent = d.name + " (#" + d.id + ", " + d.episodes + " episodes)";
      s.append(o);
    }
  }
  sel.value = keep;
  await refresh();
}

$("signin-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const token = $("token-input").value.trim();
  $("token-input").value = "";
  try { await signIn({ token }); } catch (e) { showSignin(e.message); return; }
  start();
});
$("sign-out").addEventListener("click", async () => { await signOut(); showSignin("signed out"); });

// --- agreement -----------------------------------------------------------------------------------------

// Fleiss' κ over a handful of episodes is dominated by chance: with one episode it only says whether
// that episode's five labels agreed. Below this many fully labeled episodes the page says so.
const KAPPA_MIN_EPISODES = 10;
function kappaCaveat(n) {
  if (n >= KAPPA_MIN_EPISODES) return "";
  return " (only " + n + " episode" + (n === 1 ? "" : "s") + ": too few for a reliable κ, read it as a hint)";
}

async function refreshAgreement() {
  const a = await api("GET", "/admin/agreement" + datasetQuery());
  const rule = a.consensus_rule;
  $("agreement-rule").textContent = "Consensus: at least " + rule.agreement_threshold + " of " + rule.required_labels +
    " labels agree; otherwise an admin adjudicates. κ is computed over episodes with exactly " + rule.required_labels + " labels.";
  const body = $("agreement-table").querySelector("tbody");
  const abody = $("annotator-table").querySelector("tbody");
  body.innerHTML = ""; abody.innerHTML = "";
  const scopes = [a.overall, ...a.datasets];
  for (const s of scopes) {
    const f = s.fleiss;
    const shares = ["stable", "loose", "drop"].map((c) => fmt(s.class_shares[c], 2)).join(" / ");
    const perClass = ["stable", "loose", "drop"].map((c) => fmt(f.category_kappa[c], 2)).join(" / ");
    const kappa = s.kappa === null ? "— (" + s.kappa_reason + ")" : fmt(s.kappa) + kappaCaveat(s.rated_episodes);
    body.append(row([td(s.scope), td(String(s.episodes)), td(String(s.rated_episodes)), td(kappa, "kappa"),
      td(fmt(s.raw_agreement)), td(fmt(f.expected)), td(shares), td(perClass),
      td(String(s.statuses.pending)), td(String(s.statuses.consensus)),
      td(String(s.statuses.needs_adjudication)), td(String(s.statuses.adjudicated))]));
    for (const an of s.annotators) {
      abody.append(row([td(s.scope), td(an.annotator), td(String(an.compared)), td(String(an.agreed)), td(fmt(an.fraction, 2))]));
    }
  }
}

// --- episodes ---------------------------------------------------------------------------------------------

const SHORT = { stable: "S", loose: "L", drop: "D" };

async function refreshEpisodes() {
  const status = $("status-filter").value;
  const q = [datasetQuery(""), status ? "status=" + status : ""].filter(Boolean).join("&");
  const data = await api("GET", "/admin/episodes" + (q ? "?" + q : ""));
  $("episode-count").textContent = data.total + " shown";
  const body = $("episode-table").querySelector("tbody");
  body.innerHTML = "";
  for (const e of data.episodes) {
    const c = e.consensus;
    const labels = e.labels.map((l) => SHORT[l.label] + (l.deformation ? "*" : "")).join(" ");
    const tr = row([td(String(e.id)), td(e.dataset + " #" + e.episode_index), td(e.mode), td(e.suggested_outcome || "—"),
      td(labels || "—"), td(c.counts.stable + " / " + c.counts.loose + " / " + c.counts.drop),
      td(c.status, "status-" + c.status), td(c.label ? c.label + (c.deformation ? " + def." : "") : "—"),
      td(e.locked ? "locked" : "")]);
    tr.className = "clickable" + (st.selected === e.id ? " selected" : "");
    tr.dataset.episode = String(e.id);
    tr.addEventListener("click", () => selectEpisode(e.id));
    body.append(tr);
  }
}

async function selectEpisode(id) {
  st.selected = id;
  for (const tr of $("episode-table").querySelectorAll("tbody tr")) tr.classList.toggle("selected", tr.dataset.episode === String(id));
  showDetail(await api("GET", "/admin/episodes/" + id));
}

function showDetail(d) {
  st.detail = d;
  $("detail").hidden = false;
  $("detail-title").textContent = "#" + d.id + " · " + d.dataset + " #" + d.episode_index + " · " + d.mode + " · " + d.task;
  const lb = $("detail-labels").querySelector("tbody");
  lb.innerHTML = "";
  for (const l of d.labels) lb.append(row([td(l.annotator), td(l.label), td(l.deformation ? "yes" : "")]));
  const c = d.consensus;
  $("detail-consensus").textContent = "status: " + c.status + (c.label ? " · outcome " + c.label + (c.deformation ? " with deformation" : "") : "") +
    " · " + c.n_labels + " of " + c.required_labels + " labels" + (d.decision ? " · decided by " + d.decision.admin + ": " + d.decision.reason : "");
  $("detail-consensus").className = "status-" + c.status;
  $("adjudicate-form").hidden = !(c.status === "needs_adjudication" || c.status === "adjudicated");
  $("lock").disabled = d.locked || !(c.status === "consensus" || c.status === "adjudicated");
  $("unlock").disabled = !d.locked;
  const hb = $("detail-history").querySelector("tbody");
  hb.innerHTML = "";
  for (const h of d.history) hb.append(row([td(h.changed_at), td(h.annotator), td(String(h.revision)), td(h.action), td(h.label), td(h.deformation ? "yes" : ""), td(h.note)]));
  const ab = $("detail-adjudications").querySelector("tbody");
  ab.innerHTML = "";
  for (const a of d.adjudications) ab.append(row([td(a.decided_at), td(a.admin), td(a.label), td(a.deformation ? "yes" : ""), td(a.reason)]));
}

$("adjudicate-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  if (!st.detail) return;
  try {
    const d = await api("POST", "/admin/episodes/" + st.detail.id + "/adjudicate", {
      label: $("adj-label").value, deformation: $("adj-deformation").checked, reason: $("adj-reason").value,
    });
    $("adj-reason").value = "";
    toast("adjudicated: " + d.consensus.label);
    showDetail(d);
    await refreshSummaries();
  } catch (e) { toast(e.message, true); }
});

for (const [id, action] of [["lock", "lock"], ["unlock", "unlock"]]) {
  $(id).addEventListener("click", async () => {
    if (!st.detail) return;
    try {
      showDetail(await api("POST", "/admin/episodes/" + st.detail.id + "/" + action));
      toast(action + "ed");
      await refreshSummaries();
    } catch (e) { toast(e.message, true); }
  });
}

// --- delete, trash, restore, purge ----------------------------------------------------------------------

$("delete-episode").addEventListener("click", async () => {
  if (!st.detail) return;
  try {
    const r = await api("POST", "/episodes/" + st.detail.id + "/delete", { reason: "deleted from label administration" });
    toast(r.detail);
    await refresh();
    await refreshTrash();
  } catch (e) { toast(e.message, true); }
});

async function refreshTrash() {
  const id = $("dataset").value;
  const body = $("trash-table").querySelector("tbody");
  body.innerHTML = "";
  $("empty-trash").hidden = true;
  if (!id) { $("trash-count").textContent = "pick a dataset"; return; }
  const data = await api("GET", "/datasets/" + id + "/trash");
  $("trash-count").textContent = data.count ? data.count + " deleted episode(s)" : "the trash is empty";
  $("empty-trash").hidden = !data.count;
  for (const e of data.episodes) {
    const b = document.createElement("button");
    b.className = "small"; b.textContent = "Restore"; b.dataset.restore = String(e.id);
    b.addEventListener("click", async () => {
      try { toast((await api("POST", "/episodes/" + e.id + "/restore")).detail); await refresh(); await refreshTrash(); }
      catch (err) { toast(err.message, true); }
    });
    const action = document.createElement("td"); action.append(b);
    body.append(row([td(String(e.id)), td(e.deleted_from_index === null ? "—" : String(e.deleted_from_index)), td(e.mode),
      td(String(e.length_frames)), td(e.task), td(String(e.labels)), td(e.pending ? "pending" : "in trash"), action]));
  }
}

$("refresh-trash").addEventListener("click", () => refreshTrash().catch((e) => toast(e.message, true)));
$("empty-trash").addEventListener("click", async () => {
  const id = $("dataset").value;
  if (!id || !confirm("Delete every episode in this trash FOR GOOD? This cannot be undone.")) return;
  try { toast((await api("POST", "/datasets/" + id + "/purge")).summary); await refreshTrash(); await start(); }
  catch (e) { toast(e.message, true); }
});

// --- screening and selections -------------------------------------------------------------------------------

function syncScreenForm() {
  const visual = $("screen-kind").value === "visual";
  for (const el of document.querySelectorAll(".visual-only")) el.hidden = !visual;
}
$("screen-kind").addEventListener("change", syncScreenForm);

$("screen-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const kind = $("screen-kind").value;
  const body = { dataset_id: parseInt($("screen-dataset").value, 10), n: parseInt($("screen-n").value, 10),
    export: $("screen-export").checked };
  if ($("screen-mode").value) body.mode = $("screen-mode").value;
  if ($("screen-output").value.trim()) body.output_name = $("screen-output").value.trim();
  if (kind === "visual") {
    body.method = $("screen-method").value; body.seed = parseInt($("screen-seed").value, 10);
    body.require_resolved = $("screen-resolved").checked;
  }
  $("screen-submit").disabled = true;
  $("screen-result").textContent = "running " + kind + " screening" + (body.export ? " and exporting (re-encodes the videos)…" : "…");
  try {
    const r = await api("POST", "/admin/screening/" + kind, body);
    const picked = r.selected_episodes.map((e) => "#" + e.episode_index).join(" ");
    $("screen-result").textContent = "selection " + r.selection_id + ": " + r.selected_episodes.length + " of " +
      r.source_episodes.length + " pool episodes (" + r.rule.criteria + ")\n" + picked +
      (r.export ? "\nexported to " + r.export.root + " (" + r.export.frames + " frames)" : "");
    toast("selection " + r.selection_id + " recorded");
    await refreshSelections();
  } catch (e) {
    $("screen-result").textContent = "refused: " + e.message;
    toast(e.message, true);
  } finally { $("screen-submit").disabled = false; }
});

async function refreshSelections() {
  const data = await api("GET", "/admin/selections");
  const body = $("selection-table").querySelector("tbody");
  body.innerHTML = "";
  for (const s of data.selections) {
    const rule = s.rule.kind === "visual" ? "n=" + s.rule.n + " " + s.rule.method + (s.rule.seed !== null ? " seed " + s.rule.seed : "")
      : "top " + s.rule.n + " by CQ-near occupancy";
    body.append(row([td(String(s.id)), td(s.kind), td(s.created_at), td(rule), td(String(s.source_episode_ids.length)),
      td(String(s.selected_episode_ids.length)), td(s.output_root || "—")]));
  }
}

// --- exports -------------------------------------------------------------------------------------------------

async function download(fmtName) {
  try {
    const res = await request("GET", "/admin/labels." + fmtName + datasetQuery());
    const url = URL.createObjectURL(await res.blob());
    const a = document.createElement("a");
    a.href = url; a.download = "labels." + fmtName;
    document.body.append(a); a.click(); a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 1000);
  } catch (e) { toast(e.message, true); }
}
$("export-csv").addEventListener("click", () => download("csv"));
$("export-json").addEventListener("click", () => download("json"));

async function refreshSummaries() { await Promise.all([refreshAgreement(), refreshEpisodes()]); }
async function refresh() {
  try {
    await Promise.all([refreshSummaries(), refreshSelections()]);
    if (st.selected) await selectEpisode(st.selected);
  } catch (e) { toast(e.message, true); }
}
$("refresh").addEventListener("click", refresh);
$("dataset").addEventListener("change", refresh);
$("status-filter").addEventListener("change", () => refreshEpisodes().catch((e) => toast(e.message, true)));

syncScreenForm();
start();
