"""Recorded episodes, from the episode index."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Depends, HTTPException, Path
from pydantic import BaseModel, ConfigDict, Field

from server.api.deps import operator, principal, runtime, staff
from server.auth import Principal, Role
from server.fields import Text

router = APIRouter()
Runtime = Annotated[Any, Depends(runtime)]
Id = Annotated[int, Path(ge=1, le=2**63 - 1)]


class DeleteBody(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    reason: Text = Field("", max_length=2000)


def admin_only(who: Annotated[Principal, Depends(principal)]) -> Principal:
    """A purge cannot be undone: admins only."""
    if not who.has(Role.ADMIN):
        raise HTTPException(403, f"user {who.name!r} has role {who.role.value!r}; a purge is for admins only")
    return who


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


def _lookup(fn: Any, *args: Any) -> dict[str, Any]:
    try:
        return fn(*args)
    except LookupError as exc:
        raise HTTPException(404, str(exc)) from None


@router.post("/episodes/{episode_id}/delete")
def delete_episode(episode_id: Id, who: Annotated[Principal, Depends(operator)], rt: Runtime,
                   body: Annotated[DeleteBody | None, Body()] = None) -> dict[str, Any]:
    """Delete: out of labeling queues, screening and training at once, and out of the LeRobot files
    into the dataset's trash (``removed_from_dataset``; false while an episode is being recorded or
    saved: it leaves them after that save). ``restore`` brings it back; a purge empties the trash."""
    return _lookup(rt.delete_episode, episode_id, (body or DeleteBody()).reason)


@router.post("/episodes/{episode_id}/restore")
def restore_episode(episode_id: Id, who: Annotated[Principal, Depends(operator)],
                    rt: Runtime) -> dict[str, Any]:
    """A trashed episode comes back as the dataset's last episode (labels kept); a delete still
    pending only loses its mark. 409 while an episode is being recorded."""
    return _lookup(rt.restore_episode, episode_id)


@router.get("/datasets/{dataset_id}/trash")
def dataset_trash(dataset_id: Id, who: Annotated[Principal, Depends(operator)],
                  rt: Runtime) -> dict[str, Any]:
    """The dataset's deleted episodes: in the trash, or still pending (``pending``)."""
    return _lookup(rt.dataset_trash, dataset_id)


@router.post("/datasets/{dataset_id}/purge")
def purge_dataset(dataset_id: Id, who: Annotated[Principal, Depends(admin_only)],
                  rt: Runtime) -> dict[str, Any]:
    """Empty the dataset's trash for good (irreversible): its episodes cannot be restored after this."""
    return _lookup(rt.purge_dataset, dataset_id)
