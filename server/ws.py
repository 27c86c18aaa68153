"""Telemetry over WebSocket (``/ws/telemetry``) and JPEG video over WebSocket (``/ws/video``).

``TelemetryPump`` is one thread that holds the control loop's latest-only subscription, turns each
``StepRecord`` into a JSON sample (off the loop thread) and publishes it to a ``LatestValue``. Every
client has its own asyncio task that awaits the next version and sends it: a slow client skips
samples (the ``step`` numbers show the gap), never queues them, and never slows the loop or the
other clients.
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from controller.loop import StepRecord
from server.auth import Role
from server.streams import LatestValue, pack_ws_frame

router = APIRouter()


def _clean(value: Any) -> Any:
    """JSON-safe copy: NaN/inf become null (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def telemetry_sample(
    record: StepRecord, runtime: Any, generation: int, nominal_period_s: float, pump_dropped: int
) -> dict[str, Any]:
    """One telemetry message for the browser from a loop step and the session state."""
    m = record.metrics
    left, right = m.left, m.right
    history = runtime.loop_history(25)
    periods = [r.period_s for r in history if math.isfinite(r.period_s)]
    if len(periods) >= 2:
        mean = sum(periods) / len(periods)
        jitter_ms = 1e3 * math.sqrt(sum((p - mean) ** 2 for p in periods) / len(periods))
        worst_ms = 1e3 * max(abs(p - nominal_period_s) for p in periods)
    else:
        jitter_ms = worst_ms = math.nan
    session = runtime.session_state()
    rec = session.get("recording")
    return _clean(
        {
            "type": "telemetry",
            "generation": generation,
            "step": record.step,
            "t_s": record.t_s,
            "tick_wall_s": runtime.tick_wall_time(generation, record.step),
            "state": record.state,
            "action": record.action,
            "events": list(record.events),
            "intent_mode": record.intent.mode.value,
            "intent_closed": record.intent_closed,
            "fn": {"left": left.fn, "right": right.fn, "min": m.fn_min},
            "thresholds": runtime.thresholds,
            "shear": {
                "left": [left.shear_x_px, left.shear_y_px],
                "right": [right.shear_x_px, right.shear_y_px],
            },
            "cop": {"left": [left.cop_x, left.cop_y], "right": [right.cop_x, right.cop_y]},
            "contact_area": {"left": left.contact_area, "right": right.contact_area},
            "slip": {"left": bool(left.slip), "right": bool(right.slip)},
            "tactile_error": m.error,
            "tactile_age_ms": 1e3 * (record.t_s - m.t_s),
            "gripper": {
                "opening_mm": record.gripper.opening_mm,
                "effort_nm": record.gripper.effort_nm,
                "command_mm": record.command.position_mm,
            },
            "loop": {
                "hz": record.loop_hz,
                "period_ms": 1e3 * record.period_s,
                "jitter_ms": jitter_ms,
                "worst_deviation_ms": worst_ms,
                "compute_ms": 1e3 * record.compute_s,
                "overruns": record.overruns,
            },
            "recording": rec,
            "dropped": {
                "telemetry_pump": pump_dropped,
                "recording_refused": rec["refused"] if rec else 0,
                "recording_skipped": rec["skipped"] if rec else 0,
            },
            "session": {
                k: session[k]
                for k in (
                    "mode",
                    "armed",
                    "estopped",
                    "scripted",
                    "last_scripted",
                    "scene",
                    "episodes_saved",
                    "last_episode",
                    "errors",
                    "safety",
                    "saving",
                    "busy",
                    "sim",
                )
            },
            "loop_status": session.get("loop"),
            "devices": session.get("devices"),
        }
    )


class TelemetryPump:
    """Thread: loop subscription → JSON sample → ``latest`` (re-subscribes when the scene is rebuilt)."""

    def __init__(self, runtime: Any) -> None:
        self._runtime = runtime
        self.latest: LatestValue[str] = LatestValue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.samples = 0
        self.error: str | None = None

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="telemetry-pump", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def _run(self) -> None:
        rt = self._runtime
        period = rt.config.reflex.period_s
        sub = None
        generation = -1
        while not self._stop.is_set():
            try:
                if sub is None or generation != rt.generation or sub.closed:
                    if sub is not None:
                        sub.close()
                    generation, sub = rt.subscribe()
                record = sub.get(0.2)
                if record is None:
                    continue
                sample = telemetry_sample(record, rt, generation, period, sub.dropped)
                self.latest.publish(json.dumps(sample, separators=(",", ":")))
                self.samples += 1
            except Exception as exc:  # e.g. the station is being rebuilt; retry shortly
                self.error = f"{type(exc).__name__}: {exc}"
                sub = None
                self._stop.wait(0.1)
        if sub is not None:
            sub.close()


FIRST_MESSAGE_TIMEOUT_S = 5.0


async def _authorize(ws: WebSocket) -> bool:
    """Accept, then sign in by the session cookie or ``Authorization`` header, else by a first message
    ``{"token": "..."}`` within 5 s. Refusals are close codes (4401 no/invalid credential, 4403 an
    annotator), which a browser can read, unlike a refused handshake's HTTP status."""
    from server.auth import SESSION_COOKIE, bearer
    from server.security import WS_FORBIDDEN, WS_UNAUTHENTICATED

    await ws.accept()
    policy = ws.app.state.auth
    token, cookie = bearer(ws.headers.get("authorization")), ws.cookies.get(SESSION_COOKIE)
    principal = policy.resolve(token, cookie)
    if principal is None and not (token or cookie):  # nothing presented: maybe a first message
        try:
            first = json.loads(await asyncio.wait_for(ws.receive_text(), FIRST_MESSAGE_TIMEOUT_S))
            token = first.get("token") if isinstance(first, dict) else None
            principal = policy.resolve(token) if isinstance(token, str) and len(token) <= 200 else None
        except (TimeoutError, ValueError, KeyError, WebSocketDisconnect, RuntimeError):
            principal = None
    if principal is None:
        await ws.close(code=WS_UNAUTHENTICATED, reason="authentication required: session cookie, "
                       "Authorization header or a first message {\"token\": ...}")
        return False
    if principal.has(Role.ANNOTATOR):  # live session details would unblind labeling
        await ws.close(code=WS_FORBIDDEN, reason="annotators cannot watch the live station")
        return False
    return True


async def _drain(ws: WebSocket) -> None:
    # Reading is what notices a client that went away; messages from the client (e.g. a first-message
    # token sent although the cookie signed it in) are ignored.
    while True:
        await ws.receive_text()


@router.websocket("/ws/telemetry")
async def telemetry(ws: WebSocket) -> None:
    """Streams telemetry samples at the loop rate; a slow client gets the newest sample only."""
    if not await _authorize(ws):
        return
    pump: TelemetryPump = ws.app.state.telemetry
    reader = asyncio.create_task(_drain(ws))
    version = 0
    try:
        while not reader.done():
            version, text = await pump.latest.next(version, timeout_s=1.0)
            if text is None:
                continue
            # Shared JSON plus this client's send time (for latency measurement).
            await ws.send_text(f'{text[:-1]},"sent_wall_s":{time.time():.6f}}}')
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        reader.cancel()


@router.websocket("/ws/video")
async def video(ws: WebSocket) -> None:
    """JPEG frames of the requested streams (``?streams=front,wrist``), newest frame per stream."""
    if not await _authorize(ws):
        return
    streams = ws.app.state.streams
    wanted = [s for s in (ws.query_params.get("streams") or "front,wrist").split(",") if s]
    unknown = [s for s in wanted if s not in streams.encoders]
    if unknown or not wanted or len(wanted) > len(streams.encoders):
        reason = f"unknown streams {unknown}; known: {sorted(streams.encoders)}"
        await ws.close(code=4400, reason=reason[:120])
        return
    encoders = [streams.encoders[s] for s in wanted]
    reader = asyncio.create_task(_drain(ws))
    sent = {e.name: 0 for e in encoders}
    watches = [e.latest.watch() for e in encoders]
    for w in watches:
        w.__enter__()
    try:
        while not reader.done():
            pending = [asyncio.create_task(e.latest.next(sent[e.name], timeout_s=1.0)) for e in encoders]
            _, rest = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
            for task in rest:
                task.cancel()
            for enc in encoders:
                version, frame = enc.latest.get()
                if frame is not None and version > sent[enc.name]:
                    sent[enc.name] = version
                    await ws.send_bytes(pack_ws_frame(frame, time.time()))
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        reader.cancel()
        for w in watches:
            w.__exit__()
