"""Request guards in front of every route: Host and Origin checks and a request-size limit (ASGI).

* **Host** (every request and WebSocket): the ``Host`` header must name a loopback address or one
  of ``allowed_hosts`` (the ``--host`` the station binds, ``--allowed-host``). A web page on a
  foreign domain that re-points its DNS name at 127.0.0.1 (DNS rebinding) sends its own name and is
  refused with 421.
* **Origin** (state-changing methods and WebSocket upgrades): a browser names the page that makes
  the request; it must be the station itself (same scheme-less ``host:port`` as ``Host``) or one
  of ``allowed_origins``. A cross-site POST (``Sec-Fetch-Site: cross-site`` or a foreign
  ``Origin``) gets 403 before any route runs; a foreign WebSocket is accepted and closed with 4403.
  Requests without ``Origin`` (curl, scripts) pass here and still need a token.
* **Size**: a body over ``max_body_bytes`` gets 413 (``Content-Length`` checked first, a chunked
  body counted as it arrives, before the route parses anything).
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable, MutableMapping
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

from server.auth import is_loopback

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

STATE_CHANGING = frozenset({"POST", "PUT", "PATCH", "DELETE"})
WS_UNAUTHENTICATED = 4401
WS_FORBIDDEN = 4403
WS_BAD_REQUEST = 4400


@dataclass(frozen=True, slots=True)
class GuardConfig:
    allowed_hosts: tuple[str, ...] = ()
    """Host names accepted besides loopback ones (e.g. the LAN address ``serve --host`` binds)."""
    allowed_origins: tuple[str, ...] = ()
    """Extra browser origins (``scheme://host:port``) allowed to change state and open WebSockets."""
    max_body_bytes: int = 1 << 20

    def validate(self) -> GuardConfig:
        from controller.config_loader import require

        require(1024 <= self.max_body_bytes <= 1 << 30, "max_body_bytes", "must be 1 KiB .. 1 GiB")
        for origin in self.allowed_origins:
            parts = urlsplit(origin)
            require(parts.scheme in ("http", "https") and bool(parts.netloc) and not parts.path.strip("/"),
                    "allowed_origins", f"{origin!r} is not scheme://host[:port]")
        return self


def host_name(netloc: str) -> str:
    """``host`` of ``host:port`` / ``[v6]:port`` (lower case)."""
    netloc = netloc.strip().lower()
    if netloc.startswith("["):
        return netloc[1:].split("]", 1)[0]
    return netloc.rsplit(":", 1)[0] if netloc.count(":") == 1 else netloc


@dataclass
class RequestGuard:
    """ASGI middleware applying ``GuardConfig`` (see the module docstring)."""

    app: ASGIApp
    config: GuardConfig = field(default_factory=GuardConfig)

    def host_allowed(self, host_header: str) -> bool:
        if not host_header:
            return False
        name = host_name(host_header)
        return is_loopback(name) or name in {h.lower() for h in self.config.allowed_hosts}

    def origin_allowed(self, origin: str, host_header: str) -> bool:
        origin = origin.strip().lower().rstrip("/")
        if origin in {o.lower().rstrip("/") for o in self.config.allowed_origins}:
            return True
        parts = urlsplit(origin)
        return parts.scheme in ("http", "https") and parts.netloc == host_header.strip().lower()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        host = headers.get("host", "")
        if not self.host_allowed(host):
            reason = f"Host {host!r} is not this station (loopback or --allowed-host only)"
            if kind == "websocket":
                await _ws_refuse(receive, send, WS_FORBIDDEN, reason)
            else:
                await _respond(send, 421, reason)
            return
        origin = headers.get("origin")
        cross_site = headers.get("sec-fetch-site") == "cross-site"
        guarded = kind == "websocket" or scope.get("method", "GET").upper() in STATE_CHANGING
        if guarded and (cross_site or (origin is not None and not self.origin_allowed(origin, host))):
            reason = f"cross-origin request from {origin or 'another site'!r} refused"
            if kind == "websocket":
                await _ws_refuse(receive, send, WS_FORBIDDEN, reason)
            else:
                await _respond(send, 403, reason)
            return
        if kind == "http":
            limit = self.config.max_body_bytes
            length = headers.get("content-length")
            if length is not None and (not length.isdigit() or int(length) > limit):
                await _respond(send, 413, f"request body over {limit} bytes")
                return
            body_ok, receive = await _bounded(receive, limit)
            if not body_ok:
                await _respond(send, 413, f"request body over {limit} bytes")
                return
        await self.app(scope, receive, send)


async def _bounded(receive: Receive, limit: int) -> tuple[bool, Receive]:
    """Read the whole body (at most ``limit`` bytes) and replay it to the app."""
    chunks: list[bytes] = []
    size = 0
    while True:
        message = await receive()
        if message["type"] != "http.request":  # the client went away: let the app see it
            chunks_done = [message]
            break
        size += len(message.get("body", b""))
        if size > limit:
            return False, receive
        chunks.append(message.get("body", b""))
        if not message.get("more_body", False):
            chunks_done = []
            break
    body = b"".join(chunks)
    replayed = False

    async def replay() -> Message:
        nonlocal replayed
        if not replayed:
            replayed = True
            if chunks_done:
                return chunks_done[0]
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return True, replay


async def _respond(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


async def _ws_refuse(receive: Receive, send: Send, code: int, reason: str) -> None:
    """Accept, then close with ``code``: browsers show close codes, not a handshake's HTTP status."""
    message = await receive()
    if message["type"] != "websocket.connect":
        return
    await send({"type": "websocket.accept"})
    await send({"type": "websocket.close", "code": code, "reason": reason[:120]})
