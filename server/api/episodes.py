"""Recorded episodes, from the episode index."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Path

from server.api.deps import runtime, staff
from server.auth import Principal

router = APIRouter()
Runtime = Annotated[Any, Depends(runtime)]


@router.get("/episodes")
def list_episodes(who: Annotated[Principal, Depends(staff)], rt: Runtime) -> dict[str, Any]:
    episodes = rt.episodes()
    return {"count": len(episodes), "episodes": episodes}


@router.get("/episodes/{episode_id}")
def get_episode(
    episode_id: Annotated[int, Path(ge=1, le=2**63 - 1)],
    who: Annotated[Principal, Depends(staff)],
    rt: Runtime,
) -> dict[str, Any]:
    ep = rt.episode(episode_id)
    if ep is None:
        raise HTTPException(404, f"no episode with id {episode_id}")
    return ep
