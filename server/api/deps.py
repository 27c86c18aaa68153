"""Request dependencies: the runtime and who is asking (``Principal``), with role checks."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request

from server.auth import Principal, Role


def _token(request: Request) -> str | None:
    header = request.headers.get("authorization")
    if header and header.lower().startswith("bearer "):
        return header[7:].strip()
    return request.query_params.get("token")


def principal(request: Request) -> Principal:
    token = _token(request)
    who = request.app.state.auth.resolve(token)
    if who is None:
        raise HTTPException(
            401,
            # Worded for the person at the page; the API's mechanics are in docs/server.md.
            "this token is not valid (mistyped, or its user was removed): sign in with a current token"
            if token
            else "sign in first: this station needs a token (an admin creates one with "
            "`reflex-station users add NAME --role ROLE`)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return who


def operator(who: Annotated[Principal, Depends(principal)]) -> Principal:
    """Robot-moving and recording endpoints: operators only."""
    if who.role is not Role.OPERATOR:
        raise HTTPException(
            403,
            f"user {who.name!r} has role {who.role.value!r}; only an operator may move the robot or record",
        )
    return who


def staff(who: Annotated[Principal, Depends(principal)]) -> Principal:
    """Endpoints that show collection details (mode, task, suggested outcome, labels): never an
    annotator, whose labels must stay blind to them (see ``server.api.labeling``)."""
    if who.role is Role.ANNOTATOR:
        raise HTTPException(
            403, f"user {who.name!r} is an annotator; episode and session details are hidden while labeling",
        )
    return who


def runtime(request: Request):
    return request.app.state.runtime
