"""MJPEG camera streams (``multipart/x-mixed-replace``), the zero-JavaScript fallback."""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi import Path as PathParam
from fastapi.responses import StreamingResponse

from server.api.deps import staff
from server.auth import Principal

router = APIRouter()
BOUNDARY = "reflexframe"


@router.get("/streams")
def list_streams(request: Request, who: Annotated[Principal, Depends(staff)]) -> dict:
    streams = request.app.state.streams
    return {
        "streams": sorted(streams.encoders),
        "width": streams.config.width,
        "height": streams.config.height,
        "status": streams.status(),
    }


@router.get("/streams/{name}.mjpg")
async def mjpeg(
    name: Annotated[str, PathParam(max_length=64)],
    request: Request,
    who: Annotated[Principal, Depends(staff)],
) -> StreamingResponse:
    streams = request.app.state.streams
    encoder = streams.encoders.get(name)
    if encoder is None:
        raise HTTPException(404, f"no stream {name!r}; streams: {sorted(streams.encoders)}")

    async def body() -> AsyncIterator[bytes]:
        # An async generator awaiting the encoder's next frame: no thread is held per viewer.
        version = 0
        with encoder.latest.watch():
            while not await request.is_disconnected():
                version, frame = await encoder.latest.next(version, timeout_s=1.0)
                if frame is None:
                    continue
                yield (
                    (
                        f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(frame.jpeg)}\r\n"
                        f"X-Seq: {frame.seq}\r\n\r\n"
                    ).encode()
                    + frame.jpeg
                    + b"\r\n"
                )

    return StreamingResponse(
        body(),
        media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}",
        headers={"Cache-Control": "no-cache, no-store, must-revalidate", "Pragma": "no-cache"},
    )
