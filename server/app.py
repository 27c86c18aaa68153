"""FastAPI application factory: REST under ``/api``, WebSockets under ``/ws``, the console at ``/``.

``create_app(settings)`` builds the app; its lifespan starts the ``StationRuntime``, the telemetry
pump and the stream encoders, and stops them in reverse order (the runtime's ``stop`` saves or
discards the open episode, opens the gripper and closes the devices). Errors map to 4xx with the
reason: a request that does not fit the station's state is 409, a malformed one 422 (pydantic) or
400, an unknown resource 404.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from controller.config_loader import ConfigError
from controller.hardware.interfaces import DeviceError
from server.api.deps import staff
from server.auth import (
    SESSION_KEY_FILE,
    USERS_FILE,
    AuthError,
    AuthPolicy,
    Principal,
    SessionSigner,
    UserStore,
)
from server.jobs.service import JobsConfig
from server.runtime import STREAM_NAMES, RuntimeConfig, RuntimeConflict, StationRuntime
from server.security import GuardConfig, RequestGuard
from server.streams import CameraStreams, StreamConfig
from server.viewer import Viewer3D, ViewerConfig, runtime_source
from storage.labeling import LabelingConfig

log = logging.getLogger("reflex_station.server")
WEB_DIR = Path(__file__).resolve().parent.parent / "web"


@dataclass(frozen=True, slots=True)
class ServerSettings:
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    guard: GuardConfig = field(default_factory=GuardConfig)
    """Host/Origin checks and the request-size limit (``server.security``); auth is always on."""
    streams: StreamConfig = field(default_factory=StreamConfig)
    labeling: LabelingConfig = field(default_factory=LabelingConfig)
    viewer: ViewerConfig = field(default_factory=ViewerConfig)
    """3D view (viser) on 127.0.0.1; port 0 (the default here) disables it, ``serve`` enables it."""
    jobs: JobsConfig = field(default_factory=JobsConfig)


def _conflict(_req: Request, exc: Exception) -> JSONResponse:
    return JSONResponse({"detail": str(exc)}, status_code=409)


def _bad_request(_req: Request, exc: Exception) -> JSONResponse:
    return JSONResponse({"detail": str(exc)}, status_code=400)


def _printable(value: Any) -> Any:
    """A JSON-encodable copy of a validation error (a lone surrogate in the input is escaped)."""
    if isinstance(value, str):
        return value.encode("utf-8", "backslashreplace").decode("utf-8")
    if isinstance(value, dict):
        return {_printable(k): _printable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_printable(v) for v in value]
    if value is None or isinstance(value, bool | int | float):
        return value
    return _printable(str(value))


def _invalid(_req: Request, exc: Exception) -> JSONResponse:
    return JSONResponse({"detail": _printable(jsonable_encoder(exc.errors()))}, status_code=422)


def create_app(
    settings: ServerSettings | None = None,
    runtime_factory: Callable[[RuntimeConfig], StationRuntime] = StationRuntime,
) -> FastAPI:
    settings = settings or ServerSettings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from server.ws import TelemetryPump

        runtime = runtime_factory(settings.runtime)
        runtime.start()
        from server.deploy import DeployService

        app.state.deploy = DeployService(runtime)
        pump = TelemetryPump(runtime)
        streams = CameraStreams(STREAM_NAMES, runtime.latest_frame, settings.streams)
        app.state.runtime, app.state.telemetry, app.state.streams = runtime, pump, streams
        pump.start()
        streams.start()
        viewer = Viewer3D(runtime_source(runtime), settings.viewer)
        app.state.viewer = viewer
        if settings.viewer.enabled:
            try:
                viewer.start()
            except Exception:  # the console works without the 3D view; /api/viewer says why
                log.exception("3D view did not start")
        try:
            yield
        finally:
            viewer.stop()
            streams.stop()
            pump.stop()
            app.state.deploy.close()
            runtime.stop()

    app = FastAPI(
        title="Reflex Station",
        version="0.1.0",
        lifespan=lifespan,
        description="Operator console API: session, gripper, recording, episodes, simulated scene.",
    )
    data_dir = Path(settings.runtime.data_dir)
    app.state.auth = AuthPolicy(UserStore(data_dir / USERS_FILE), SessionSigner(data_dir / SESSION_KEY_FILE))
    app.add_middleware(RequestGuard, config=settings.guard.validate())
    app.state.settings = settings
    for exc_type in (RuntimeConflict, DeviceError):
        app.add_exception_handler(exc_type, _conflict)
    for exc_type in (ValueError, ConfigError, AuthError):
        app.add_exception_handler(exc_type, _bad_request)
    app.add_exception_handler(RequestValidationError, _invalid)
    _storage_handlers(app)
    _document_errors(app)

    from server.api import admin, episodes, jobs, labeling, login, reports, station
    from server.api import deploy as deploy_api
    from server.api import streams as stream_api
    from server.ws import router as ws_router

    for module in (station, episodes, stream_api, labeling, admin, deploy_api, login, jobs):
        app.include_router(module.router, prefix="/api")
    labeling.install(app, settings)
    jobs.install(app, settings)
    app.include_router(reports.router)
    app.include_router(ws_router)

    if (WEB_DIR / "static").is_dir():
        app.mount("/static", StaticFiles(directory=WEB_DIR / "static"), name="static")

    @app.get("/api/viewer")
    def viewer_info(request: Request, who: Annotated[Principal, Depends(staff)]) -> dict[str, Any]:
        """Where the console's 3D view (viser, loopback only) is served, or why it is not."""
        return request.app.state.viewer.info()

    @app.get("/", include_in_schema=False)
    def root() -> RedirectResponse:
        return RedirectResponse("/console")

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> FileResponse:
        return FileResponse(WEB_DIR / "static" / "favicon.ico", media_type="image/x-icon")

    @app.get("/console", include_in_schema=False)
    def console() -> FileResponse:
        return FileResponse(WEB_DIR / "console.html", headers={"Cache-Control": "no-cache"})

    @app.get("/login", include_in_schema=False)
    def login_page() -> FileResponse:
        return FileResponse(WEB_DIR / "login.html", headers={"Cache-Control": "no-store"})

    return app


ERROR_RESPONSES: dict[int, str] = {
    400: "a value the station cannot use", 401: "no or invalid credential", 403: "wrong role or a "
    "cross-origin request", 404: "no such resource", 409: "conflicts with the station's state",
    413: "request body too large", 421: "unknown Host (loopback or --allowed-host only)",
}


def _document_errors(app: FastAPI) -> None:
    """Every operation's schema lists the error statuses any route may give, each ``{detail}``."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        schema.setdefault("components", {}).setdefault("schemas", {})["Error"] = {
            "type": "object", "properties": {"detail": {"type": "string"}}, "required": ["detail"]}
        for operations in schema.get("paths", {}).values():
            for operation in operations.values():
                responses = operation.setdefault("responses", {})
                for status, what in ERROR_RESPONSES.items():
                    responses.setdefault(str(status), {"description": what, "content": {
                        "application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}})
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def _storage_handlers(app: FastAPI) -> None:
    # Dataset state problems (an episode already open, nothing to save, disk full) are conflicts
    # with the dataset's state, not server failures.
    try:
        from storage.errors import DatasetError
    except ImportError:  # storage is optional for a bare API
        return
    app.add_exception_handler(DatasetError, _conflict)
