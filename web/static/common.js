// Shared by the labeling, admin and sign-in pages: element lookup, toasts, sign-in, and REST calls
// that turn a 4xx/5xx into an ApiError carrying the server's reason. The browser holds the session
// as an HttpOnly cookie (no token in page storage or URLs); same-origin fetches send it.
"use strict";

const $ = (id) => document.getElementById(id);

// Exchange a token ({token}) or a one-time code ({code}) for the session cookie.
async function signIn(credential) {
  return (await apiFetch("POST", "/auth/login", credential)).json();
}

async function signOut() {
  await apiFetch("POST", "/auth/logout");
}

function toast(msg, err) {
  const el = $("toast");
  el.textContent = msg;
  el.className = "show" + (err ? " err" : "");
  clearTimeout(toast.timer);
  toast.timer = setTimeout(() => { el.className = ""; }, err ? 6000 : 2000);
}

class ApiError extends Error {
  constructor(status, reason) { super(reason); this.status = status; }
}

// fetch("/api" + path) with the session cookie; resolves to the Response, rejects with ApiError.
async function apiFetch(method, path, body) {
  const headers = {};
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const res = await fetch("/api" + path, { method, headers, credentials: "same-origin",
                                           body: body === undefined ? undefined : JSON.stringify(body) });
  if (!res.ok) {
    let data = null;
    try { data = await res.json(); } catch (e) { data = null; }
    let reason = data && data.detail;
    if (Array.isArray(reason)) reason = reason.map((d) => (d.loc || []).join(".") + ": " + d.msg).join("; ");
    throw new ApiError(res.status, reason || res.statusText);
  }
  return res;
}
