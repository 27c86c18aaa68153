// Sign-in page: a one-time code in the URL fragment (#code=..., never sent in a request line) or a
// token typed in becomes the session cookie; then on to ?next= (a path on this station) or the
// page that fits the user's role.
"use strict";

function nextPage(user) {
  const next = new URLSearchParams(location.search).get("next") || "";
  if (next.startsWith("/") && !next.startsWith("//")) return next;
  if (user.roles.includes("operator")) return "/console";
  if (user.roles.includes("annotator")) return "/label";
  return "/admin";
}

async function finish(credential) {
  try {
    const data = await signIn(credential);
    location.replace(nextPage(data.user));
  } catch (e) {
    $("signin-error").textContent = e.message;
  }
}

const code = new URLSearchParams(location.hash.slice(1)).get("code");
if (code) {
  history.replaceState(null, "", location.pathname + location.search);  // the code is spent either way
  $("status").textContent = "signing in…";
  finish({ code });
}

$("signin-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const token = $("token-input").value.trim();
  $("token-input").value = "";
  finish({ token });
});
