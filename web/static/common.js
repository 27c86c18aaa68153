// Shared by the labeling and admin pages: element lookup, toasts, the token kept per page, and REST
// calls that turn a 4xx/5xx into an ApiError carrying the server's reason.
"use strict";

const $ = (id) => document.getElementById(id);

// The token from ?token=... is stored under storageKey and taken out of the address bar.
function storedToken(storageKey) {
  const fromUrl = new URLSearchParams(location.search).get("token");
  if (fromUrl) {
    localStorage.setItem(storageKey, fromUrl);
    history.replaceState(null, "", location.pathname);
  }
  return localStorage.getItem(storageKey) || "";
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

// fetch("/api" + path) with the bearer token; resolves to the Response, rejects with ApiError.
async function apiFetch(method, path, body, token) {
  const headers = {};
  if (body !== undefined) headers["Content-Type"] = "application/json";
  if (token) headers["Authorization"] = "Bearer " + token;
  const res = await fetch("/api" + path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  if (!res.ok) {
    let data = null;
    try { data = await res.json(); } catch (e) { data = null; }
    let reason = data && data.detail;
    if (Array.isArray(reason)) reason = reason.map((d) => (d.loc || []).join(".") + ": " + d.msg).join("; ");
    throw new ApiError(res.status, reason || res.statusText);
  }
  return res;
}
