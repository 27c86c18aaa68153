// Deploy panel of the operator console: choose a checkpoint, policy-only or policy + arbiter, start /
// stop a rollout; shows the policy's rate, inference time and the arbiter's state. Uses console.js's
// api() and toast(); polls /api/deploy/status (4 Hz) so the telemetry socket stays unchanged.
"use strict";

(() => {
  const byId = (id) => document.getElementById(id);
  const num = (v, d = 1) => (v === null || v === undefined ? "—" : Number(v).toFixed(d));
  let withArbiter = true;

  function setArbiter(on) {
    withArbiter = on;
    byId("deploy-with-arbiter").classList.toggle("on", on);
    byId("deploy-policy-only").classList.toggle("on", !on);
    byId("deploy-g-close").disabled = !on;
    byId("deploy-g-open").disabled = !on;
  }

  async function loadCheckpoints() {
    const sel = byId("deploy-checkpoint");
    const keep = sel.value;
    const res = await api("GET", "/deploy/checkpoints");
    sel.innerHTML = "";
    for (const c of res.checkpoints) {
      const opt = document.createElement("option");
      opt.value = c.id;
      opt.textContent = `${c.id} (${c.kind})`;
      sel.appendChild(opt);
    }
    if (keep && [...sel.options].some((o) => o.value === keep)) sel.value = keep;
    byId("deploy-start").disabled = !res.checkpoints.length;
  }

  function render(st) {
    const active = !!st.active;
    byId("deploy-stop").disabled = !active;
    byId("deploy-start").disabled = active || !byId("deploy-checkpoint").options.length;
    if (!active) {
      const last = st.last;
      byId("deploy-state").textContent = last ? `idle (last: ${last.checkpoint_id}, ${last.reason})` : "idle";
      return;
    }
    const fault = st.fault ? ` — ${st.fault}` : "";
    byId("deploy-state").textContent = `${st.phase} · ${st.mode} · ${st.checkpoint_id}${fault}`;
    const p = st.policy;
    byId("deploy-rate").textContent = `${num(p.rate_hz)} Hz (target ${num(st.rate_target_hz, 0)} Hz, ${p.actions} actions)`;
    byId("deploy-inference").textContent = `${num(p.last_inference_ms, 2)} / ${num(p.mean_inference_ms, 2)} ms`;
    const a = st.arbiter;
    byId("deploy-arbiter").textContent = st.mode === "policy_arbiter"
      ? `${a.authority} has the gripper · ${a.branch || "—"} · reflex ${a.reflex_state || "—"}${a.suppressed ? " · suppressed" : ""}`
      : `policy-only (reflex ${a.reflex_state || "—"})`;
    byId("deploy-gripper").textContent = `${num(st.policy_gripper_mm)} / ${num(st.gripper_command_mm)} mm`;
  }

  async function poll() {
    try {
      render(await api("GET", "/deploy/status"));
    } catch (e) {
      // api() already showed the reason
    } finally {
      setTimeout(poll, 250);
    }
  }

  function start() {
    const body = {
      checkpoint: byId("deploy-checkpoint").value,
      arbiter: withArbiter,
      schedule: byId("deploy-schedule").value,
      record: byId("deploy-record").checked,
      task: byId("task").value,
    };
    if (withArbiter) {
      body.g_close_mm = Number(byId("deploy-g-close").value);
      body.g_open_mm = Number(byId("deploy-g-open").value);
    }
    api("POST", "/deploy/start", body).then((st) => { render(st); toast(`rollout of ${st.checkpoint_id} started`); }).catch(() => {});
  }

  function stop() {
    api("POST", "/deploy/stop").then((st) => {
      render(st);
      const ep = st.last && st.last.episode;
      toast(ep ? `rollout stopped; saved episode ${ep.episode_index}` : "rollout stopped");
    }).catch(() => {});
  }

  byId("deploy-policy-only").onclick = () => setArbiter(false);
  byId("deploy-with-arbiter").onclick = () => setArbiter(true);
  byId("deploy-refresh").onclick = () => loadCheckpoints().catch(() => {});
  byId("deploy-start").onclick = start;
  byId("deploy-stop").onclick = stop;
  loadCheckpoints().catch(() => {});
  poll();
})();
