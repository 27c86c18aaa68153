"""Browser sign-in: a token or a one-time login code becomes a session cookie (``/api/auth``).

The cookie is HttpOnly (page scripts cannot read it) and SameSite=Strict (no other site's page
can make the browser send it); see ``server.auth`` for its format. ``serve`` prints
``/login#code=…``: the page posts the fragment's code here, so the code never appears in a request
line or an access log, and it is spent on first use.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Request, Response
from pydantic import BaseModel, ConfigDict, Field, model_validator

from server.api.deps import principal
from server.auth import SESSION_COOKIE, Principal
from server.fields import Text

router = APIRouter(prefix="/auth", tags=["sign-in"])


class LoginBody(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    token: Text | None = Field(None, min_length=1, max_length=200, description="a user's token")
    code: Text | None = Field(None, min_length=1, max_length=200, description="a one-time login code")

    @model_validator(mode="after")
    def _one(self) -> LoginBody:
        if (self.token is None) == (self.code is None):
            raise ValueError("send exactly one of 'token' or 'code'")
        return self


def _who(who: Principal) -> dict[str, Any]:
    return {"name": who.name, "role": who.role.value, "roles": sorted(r.value for r in who.roles)}


@router.post("/login")
def login(body: LoginBody, request: Request, response: Response) -> dict[str, Any]:
    """Exchange a token or a one-time code for the session cookie (401 when neither is valid)."""
    policy = request.app.state.auth
    who = (policy.store.authenticate(body.token) if body.token is not None
           else policy.store.redeem_login_code(body.code))
    if who is None:
        # Worded for the person at the sign-in form (the page shows the detail as it is).
        if body.token is not None:
            raise HTTPException(401, "this token is not valid (mistyped, or its user was removed): "
                                     "sign in with a current token")
        raise HTTPException(401, "this login link is not valid (unknown, already used or expired): "
                                 "print a new one with `reflex-station users login NAME`")
    response.set_cookie(SESSION_COOKIE, policy.sessions.issue(who.name), max_age=int(policy.sessions.ttl_s),
                        httponly=True, samesite="strict", path="/",
                        secure=request.url.scheme == "https")
    return {"ok": True, "user": _who(who)}


@router.post("/logout")
def logout(response: Response) -> dict[str, Any]:
    response.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict")
    return {"ok": True}


@router.get("/me")
def me(who: Annotated[Principal, Depends(principal)]) -> dict[str, Any]:
    """Who the cookie or token signs in (any role)."""
    return {"user": _who(who)}
