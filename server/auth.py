"""Users, roles and bearer tokens of the station server.

Users live in ``<data dir>/users.json`` (written atomically: temp file, fsync, rename). A token is 32
random bytes shown once by ``reflex-station users add``; only its SHA-256 is stored (a random
256-bit token needs no slow password hash) and it is compared in constant time.

Roles: ``operator`` may move the robot and record; ``annotator`` may only label; ``admin`` manages
users and jobs. A user may hold operator and admin together (the ``owner`` that the first ``serve``
creates); an annotator holds no other role, so a labeler never sees collection details.

Authentication is always on (``AuthPolicy``): a request names its user by ``Authorization: Bearer
<token>`` or by the browser's session cookie, never by a URL. The cookie (HttpOnly, SameSite=Strict)
holds ``name.expiry.nonce.HMAC`` signed with ``<data dir>/session.key`` (0600), so sessions survive a
restart and end when the user is removed. A browser gets it from ``POST /api/auth/login`` with a
token or a one-time login code; ``serve`` prints such a code as ``/login#code=…`` (the fragment never
reaches a server log), Jupyter-style. Only the code's SHA-256 is stored, with its expiry; it works once.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import hmac
import ipaddress
import json
import os
import re
import secrets
import tempfile
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path
from typing import Any

USERS_FILE = "users.json"
SESSION_KEY_FILE = "session.key"
SESSION_COOKIE = "reflex_session"
SESSION_TTL_S = 7 * 24 * 3600.0
LOGIN_CODE_TTL_S = 24 * 3600.0
OWNER_NAME = "owner"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class Role(StrEnum):
    OPERATOR = "operator"
    ANNOTATOR = "annotator"
    ADMIN = "admin"


@dataclass(frozen=True, slots=True)
class Principal:
    name: str
    role: Role
    """The primary role (the first one given); ``roles`` holds all of them."""
    local: bool = False
    """Always False now that authentication is always on (kept: the labeling API checks it)."""
    roles: frozenset[Role] = field(default_factory=frozenset)

    def __post_init__(self) -> None:
        if not self.roles:
            object.__setattr__(self, "roles", frozenset({self.role}))

    def has(self, role: Role) -> bool:
        return role in self.roles


def parse_roles(roles: Role | str | Iterable[Role | str]) -> tuple[Role, ...]:
    """Validated roles, in order, no repeats; an annotator holds no other role."""
    items = [roles] if isinstance(roles, Role | str) else list(roles)
    out: list[Role] = []
    for item in items:
        for part in str(item.value if isinstance(item, Role) else item).split(","):
            try:
                role = Role(part.strip())
            except ValueError:
                known = ", ".join(r.value for r in Role)
                raise AuthError(f"unknown role {part!r} (roles: {known})") from None
            if role not in out:
                out.append(role)
    if not out:
        raise AuthError("a user needs a role")
    if Role.ANNOTATOR in out and len(out) > 1:
        raise AuthError("an annotator holds no other role (labels must stay blind to collection details)")
    return tuple(out)


class AuthError(ValueError):
    """Bad user name, unknown role, duplicate user, or an unreadable user file."""


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def is_loopback(host: str) -> bool:
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class UserStore:
    """The user file; every method re-reads it, so ``users add`` works while the server runs."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()

    def _load(self) -> dict[str, dict[str, str]]:
        if not self.path.exists():
            return {}
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise AuthError(f"{self.path}: unreadable user file ({exc})") from exc
        users = data.get("users") if isinstance(data, dict) else None
        if not isinstance(users, dict):
            raise AuthError(f"{self.path}: not a user file (no 'users' object)")
        return users

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        """Thread lock plus an flock on ``users.json.lock``: ``users add`` in another process and the
        server redeeming a login code never lose each other's write."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self._lock:
            fd = os.open(self.path.with_name(self.path.name + ".lock"), os.O_RDWR | os.O_CREAT, 0o600)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
                yield
            finally:
                os.close(fd)

    def _save(self, users: dict[str, dict[str, str]]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=".users-", suffix=".tmp")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                json.dump({"users": users}, fh, indent=2, sort_keys=True)
                fh.flush()
                os.fsync(fh.fileno())
            os.chmod(tmp, 0o600)
            os.replace(tmp, self.path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    def add(self, name: str, role: Role | str | Iterable[Role | str], now: datetime | None = None) -> str:
        """Create user ``name`` with ``role`` (one role, ``"operator,admin"`` or a list); returns the
        new token (never stored in clear)."""
        if not _NAME.match(name or ""):
            raise AuthError(f"invalid user name {name!r}: use 1-64 letters, digits, '_', '.', '-'")
        roles = parse_roles(role)
        token = secrets.token_urlsafe(32)
        with self._locked():
            users = self._load()
            if name in users:
                raise AuthError(f"user {name!r} exists (remove it first to issue a new token)")
            entry: dict[str, Any] = {
                "role": roles[0].value,
                "token_sha256": hash_token(token),
                "created": (now or datetime.now(UTC)).isoformat(),
            }
            if len(roles) > 1:
                entry["roles"] = [r.value for r in roles]
            users[name] = entry
            self._save(users)
        return token

    def remove(self, name: str) -> None:
        with self._locked():
            users = self._load()
            if name not in users:
                raise AuthError(f"no user {name!r}")
            del users[name]
            self._save(users)

    def list(self) -> list[tuple[str, Role]]:
        return [(name, Role(u["role"])) for name, u in sorted(self._load().items())]

    def principals(self) -> list[Principal]:
        return [_principal(name, u) for name, u in sorted(self._load().items())]

    def get(self, name: str) -> Principal | None:
        user = self._load().get(name)
        return None if user is None else _principal(name, user)

    def authenticate(self, token: str) -> Principal | None:
        digest = hash_token(token)
        found: Principal | None = None
        for name, user in self._load().items():
            # Compare against every entry (constant time per entry, no early exit on a match).
            if hmac.compare_digest(digest, str(user.get("token_sha256", ""))):
                found = _principal(name, user)
        return found

    def ensure_owner(self, now: datetime | None = None) -> str | None:
        """On a station with no users: create ``owner`` (operator and admin); returns its token, or
        None when users exist already."""
        with self._locked():
            if self._load():
                return None
        try:
            return self.add(OWNER_NAME, (Role.OPERATOR, Role.ADMIN), now=now)
        except AuthError:  # created meanwhile by another process
            return None

    def issue_login_code(self, name: str, ttl_s: float = LOGIN_CODE_TTL_S,
                         now_s: float | None = None) -> str:
        """A one-time code that signs ``name`` in once (``POST /api/auth/login {"code"}``)."""
        code = secrets.token_urlsafe(24)
        now_s = time.time() if now_s is None else now_s
        with self._locked():
            users = self._load()
            if name not in users:
                raise AuthError(f"no user {name!r}")
            codes = [c for c in users[name].get("login_codes", []) if float(c["expires_s"]) > now_s]
            codes.append({"sha256": hash_token(code), "expires_s": now_s + ttl_s})
            users[name]["login_codes"] = codes[-5:]
            self._save(users)
        return code

    def redeem_login_code(self, code: str, now_s: float | None = None) -> Principal | None:
        """The user a valid, unexpired code belongs to; the code is spent (None: no such code)."""
        digest = hash_token(code)
        now_s = time.time() if now_s is None else now_s
        with self._locked():
            users = self._load()
            for name, user in users.items():
                codes = user.get("login_codes", [])
                keep = [c for c in codes if not hmac.compare_digest(digest, str(c.get("sha256", "")))]
                if len(keep) != len(codes):
                    hit = [c for c in codes if c not in keep]
                    user["login_codes"] = keep
                    self._save(users)
                    if all(float(c["expires_s"]) <= now_s for c in hit):
                        return None
                    return _principal(name, user)
        return None


def _principal(name: str, user: dict[str, Any]) -> Principal:
    roles = parse_roles(user.get("roles") or user["role"])
    return Principal(name, roles[0], roles=frozenset(roles))


class SessionSigner:
    """Signs and checks session cookie values ``name.expiry.nonce.mac`` (key file 0600)."""

    def __init__(self, key_path: Path, ttl_s: float = SESSION_TTL_S) -> None:
        self.key_path = Path(key_path)
        self.ttl_s = ttl_s
        self._key: bytes | None = None
        self._lock = threading.Lock()

    def _secret(self) -> bytes:
        with self._lock:
            if self._key is None:
                from storage.keyfile import load_or_create_key

                self._key = load_or_create_key(self.key_path)
            return self._key

    def _mac(self, payload: str) -> str:
        return hmac.new(self._secret(), payload.encode(), hashlib.sha256).hexdigest()

    def issue(self, name: str, now_s: float | None = None) -> str:
        expires = int((time.time() if now_s is None else now_s) + self.ttl_s)
        payload = f"{name}.{expires}.{secrets.token_hex(8)}"
        return f"{payload}.{self._mac(payload)}"

    def verify(self, value: str, now_s: float | None = None) -> str | None:
        """The user name of a genuine, unexpired session value (None otherwise)."""
        if not value or len(value) > 400:
            return None
        payload, _, mac = value.rpartition(".")
        parts = payload.split(".")
        if len(parts) < 3 or not hmac.compare_digest(mac, self._mac(payload)):
            return None
        name, expires = ".".join(parts[:-2]), parts[-2]
        try:
            if int(expires) < (time.time() if now_s is None else now_s):
                return None
        except ValueError:
            return None
        return name


@dataclass(frozen=True, slots=True)
class AuthPolicy:
    """Who is asking: a bearer token, else a session cookie; None means refuse (401)."""

    store: UserStore
    sessions: SessionSigner

    def resolve(self, token: str | None, cookie: str | None = None) -> Principal | None:
        if token:
            return self.store.authenticate(token)
        if cookie:
            name = self.sessions.verify(cookie)
            return None if name is None else self.store.get(name)  # a removed user's session ends
        return None


def bearer(header: str | None) -> str | None:
    if header and header[:7].lower() == "bearer ":
        return header[7:].strip() or None
    return None
