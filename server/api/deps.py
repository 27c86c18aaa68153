"""Request dependencies: the runtime and who is asking (``Principal``), with role checks."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request

from server.auth import SESSION_COOKIE, Principal, Role, bearer


def principal(request: Request) -> Principal:
    """The signed-in user: ``Authorization: Bearer`` or the session cookie (never a URL token)."""
    token = bearer(request.headers.get("authorization"))
    cookie = request.cookies.get(SESSION_COOKIE)
    who = request.app.state.auth.resolve(token, cookie)
    if who is None:
        hint = (" (tokens in URLs are not accepted)" if "token" in request.query_params else "")
        raise HTTPException(
            401,
            # Worded for the person at the page; the API's mechanics are in docs/server.md.
            "this token is not valid (mistyped, or its user was removed): sign in with a current token"
            if token
            else "your session is not valid any more (expired, or its user was removed): sign in again"
            if cookie
            else "sign in first: open the login link `reflex-station serve` printed (or "
            "`reflex-station users login NAME`), or send 'Authorization: Bearer <token>' (an admin "
            f"creates users with `reflex-station users add NAME --role ROLE`){hint}",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return who


def operator(who: Annotated[Principal, Depends(principal)]) -> Principal:
    """Robot-moving and recording endpoints: operators only."""
    if not who.has(Role.OPERATOR):
        raise HTTPException(
            403,
            f"user {who.name!r} has role {who.role.value!r}; only an operator may move the robot or record",
        )
    return who


def staff(who: Annotated[Principal, Depends(principal)]) -> Principal:
    """Endpoints that show collection details (mode, task, suggested outcome, labels): never an
    annotator, whose labels must stay blind to them (see ``server.api.labeling``)."""
    if who.has(Role.ANNOTATOR):
        raise HTTPException(
            403, f"user {who.name!r} is an annotator; episode and session details are hidden while labeling",
        )
    return who


def runtime(request: Request):
    return request.app.state.runtime
