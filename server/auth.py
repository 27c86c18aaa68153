"""Users, roles and bearer tokens of the station server.

Users live in ``<data dir>/users.json`` (written atomically: temp file, fsync, rename). A token is 32
random bytes shown once by ``reflex-station users add``; only its SHA-256 is stored (a random
256-bit token needs no slow password hash) and it is compared in constant time.

Roles: ``operator`` may move the robot and record; ``annotator`` may only label; ``admin`` manages
users and jobs. Robot-moving endpoints accept operators only.

Policy (``AuthPolicy``): with ``required=False`` — the default, allowed only on a loopback address —
a request without a token acts as the built-in local operator, so a newcomer can use the console at
once; a request that does carry a token is still checked. With ``required=True`` every request needs a
valid token (``Authorization: Bearer``, or ``?token=`` for WebSockets and ``<img>`` streams).
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import json
import os
import re
import secrets
import tempfile
import threading
from dataclasses import dataclass
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path

USERS_FILE = "users.json"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class Role(StrEnum):
    OPERATOR = "operator"
    ANNOTATOR = "annotator"
    ADMIN = "admin"


@dataclass(frozen=True, slots=True)
class Principal:
    name: str
    role: Role
    local: bool = False
    """The built-in loopback session (no token)."""


LOCAL_OPERATOR = Principal("local", Role.OPERATOR, local=True)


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

    def add(self, name: str, role: Role | str, now: datetime | None = None) -> str:
        """Create user ``name`` with ``role``; returns the new token (never stored in clear)."""
        if not _NAME.match(name or ""):
            raise AuthError(f"invalid user name {name!r}: use 1-64 letters, digits, '_', '.', '-'")
        try:
            role = Role(role)
        except ValueError:
            raise AuthError(f"unknown role {role!r} (roles: {', '.join(r.value for r in Role)})") from None
        token = secrets.token_urlsafe(32)
        with self._lock:
            users = self._load()
            if name in users:
                raise AuthError(f"user {name!r} exists (remove it first to issue a new token)")
            users[name] = {
                "role": role.value,
                "token_sha256": hash_token(token),
                "created": (now or datetime.now(UTC)).isoformat(),
            }
            self._save(users)
        return token

    def remove(self, name: str) -> None:
        with self._lock:
            users = self._load()
            if name not in users:
                raise AuthError(f"no user {name!r}")
            del users[name]
            self._save(users)

    def list(self) -> list[tuple[str, Role]]:
        return [(name, Role(u["role"])) for name, u in sorted(self._load().items())]

    def authenticate(self, token: str) -> Principal | None:
        digest = hash_token(token)
        found: Principal | None = None
        for name, user in self._load().items():
            # Compare against every entry (constant time per entry, no early exit on a match).
            if hmac.compare_digest(digest, str(user.get("token_sha256", ""))):
                found = Principal(name, Role(user["role"]))
        return found


@dataclass(frozen=True, slots=True)
class AuthPolicy:
    required: bool
    store: UserStore

    def resolve(self, token: str | None) -> Principal | None:
        """Who is asking: a user, the local operator (auth off, no token), or None (refuse)."""
        if token:
            return self.store.authenticate(token)
        return None if self.required else LOCAL_OPERATOR


def check_bind(host: str, auth_required: bool) -> str | None:
    """Why the server must not start on ``host`` with this auth setting (None: fine)."""
    if not is_loopback(host) and not auth_required:
        return (
            f"refusing to listen on {host}: a non-loopback address needs authentication; add --auth "
            "and create operators with `reflex-station users add NAME --role operator`"
        )
    return None
