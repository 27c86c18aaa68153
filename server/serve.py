"""``reflex-station serve`` (the station server) and ``reflex-station users`` (tokens and roles)."""

from __future__ import annotations

import argparse
import gc
from pathlib import Path
from typing import Any

from server.cli import EXIT_OK, fail

DEFAULT_DATA_DIR = "station-data"


def _serve(args: argparse.Namespace) -> int:
    from controller.config_loader import ConfigError
    from server.auth import USERS_FILE, UserStore, check_bind

    problem = check_bind(args.host, args.auth)
    if problem:
        return fail("serve", problem)
    data_dir = Path(args.data_dir)
    if args.auth:
        try:
            users = UserStore(data_dir / USERS_FILE).list()
        except ValueError as exc:
            return fail("serve", str(exc))
        if not users:
            return fail(
                "serve",
                f"--auth is on but {data_dir / USERS_FILE} has no users; create one with "
                f"`reflex-station users add NAME --role operator --data-dir {data_dir}`",
            )
    try:
        settings = _settings(args)
    except (ConfigError, OSError, ValueError) as exc:
        return fail("serve", str(exc))

    import uvicorn

    from server.app import create_app

    app = create_app(settings)
    # Everything imported so far lives for the whole process: move it out of the collector's reach so
    # a full collection scans only what the station makes later. Without this a gen-2 collection of
    # the ~150k import-time objects stops every thread for 100-650 ms on a small machine, which ages
    # the tactile metrics past the reflex's staleness horizon.
    gc.collect()
    gc.freeze()
    print(
        f"Reflex Station console: http://{args.host}:{args.port}/console  (data: {data_dir.resolve()}, "
        f"auth {'on' if args.auth else 'off: loopback local operator'})",
        flush=True,
    )
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level, ws="websockets-sansio")
    return EXIT_OK


def _settings(args: argparse.Namespace) -> Any:
    from server.app import ServerSettings
    from server.runtime import OnStop, RuntimeConfig

    station_kwargs: dict[str, Any] = {}
    if args.config:
        from controller.station_config import load_station_config

        station_kwargs["station"] = load_station_config(args.config)
    runtime = RuntimeConfig(data_dir=Path(args.data_dir), on_stop=OnStop(args.on_stop), **station_kwargs)
    return ServerSettings(runtime=runtime, auth_required=args.auth, viewer=_viewer_config(args),
                          jobs=_jobs_config(args))


def _jobs_config(args: argparse.Namespace) -> Any:
    from server.jobs.service import JobsConfig

    return JobsConfig(backend=args.jobs_backend, ray_address=args.ray_address,
                      ray_token_file=Path(args.ray_token_file) if args.ray_token_file else None,
                      max_concurrent=args.jobs_max_concurrent, lerobot_python=args.lerobot_python).validate()


def _viewer_config(args: argparse.Namespace) -> Any:
    from controller.config_loader import ConfigError
    from server.viewer import ViewerConfig

    port = getattr(args, "viewer_port", None)
    viewer = ViewerConfig(port=args.port + 1 if port is None else port)
    try:
        viewer.validate()
    except ConfigError as exc:
        raise ConfigError("--viewer-port", exc.reason) from exc
    return viewer


def _users(args: argparse.Namespace) -> int:
    from server.auth import USERS_FILE, AuthError, UserStore

    store = UserStore(Path(args.data_dir) / USERS_FILE)
    try:
        if args.users_command == "add":
            token = store.add(args.name, args.role)
            print(f"created {args.role} {args.name!r}; token (shown once, store it safely):")
            print(token)
        elif args.users_command == "remove":
            store.remove(args.name)
            print(f"removed {args.name!r}")
        else:
            for name, role in store.list():
                print(f"{name}\t{role.value}")
    except AuthError as exc:
        return fail("users", str(exc))
    return EXIT_OK


def register(subparsers: Any) -> None:
    serve = subparsers.add_parser(
        "serve",
        help="run the station server and operator console (simulated station by default)",
        description="Start the station runtime (devices, 25 Hz reflex loop, recorder) and the web console. "
        "Binds 127.0.0.1 by default; any other address requires --auth.",
    )
    serve.add_argument("--config", help="station TOML (devices, limits, simulation); default: all simulated")
    serve.add_argument(
        "--data-dir", default=DEFAULT_DATA_DIR, help="datasets, index and users (default: %(default)s)"
    )
    serve.add_argument("--host", default="127.0.0.1", help="address to listen on (default: %(default)s)")
    serve.add_argument("--port", type=int, default=8000, help="HTTP port (default: %(default)s)")
    serve.add_argument(
        "--viewer-port",
        type=int,
        default=None,
        help="3D view (viser) port, always on 127.0.0.1 (default: --port + 1; 0 disables it)",
    )
    serve.add_argument(
        "--auth",
        action="store_true",
        help="require a token on every request (mandatory on a non-loopback --host)",
    )
    serve.add_argument(
        "--on-stop",
        choices=("save", "discard"),
        default="save",
        help="what to do with an episode still recording at shutdown (default: %(default)s)",
    )
    serve.add_argument(
        "--log-level", default="warning", choices=("critical", "error", "warning", "info", "debug")
    )
    serve.add_argument("--jobs-backend", choices=("local", "ray"), default="local",
                       help="where jobs run by default: child processes here, or a Ray cluster (%(default)s)")
    serve.add_argument("--ray-address", help="Ray cluster's dashboard/job address, e.g. http://127.0.0.1:8265")
    serve.add_argument("--ray-token-file",
                       help="the Ray cluster's auth token file (default: $RAY_AUTH_TOKEN_PATH)")
    serve.add_argument("--jobs-max-concurrent", type=int, default=0,
                       help="local jobs at once (default 0: one per two CPU cores, at least one)")
    serve.add_argument("--lerobot-python", help="python of a lerobot environment for lerobot-train jobs "
                       "(default: the venv tests/lerobot_compat/build_venv.sh caches, if built)")
    serve.set_defaults(handler=_serve)

    users = subparsers.add_parser(
        "users",
        help="manage console users and their tokens",
        description="Users and roles (operator, annotator, admin) in DATA_DIR/users.json.",
    )
    users.add_argument("--data-dir", default=DEFAULT_DATA_DIR, help="(default: %(default)s)")
    sub = users.add_subparsers(dest="users_command", metavar="ACTION", required=True)
    add = sub.add_parser("add", help="create a user and print its token once")
    add.add_argument("name")
    add.add_argument("--role", required=True, choices=("operator", "annotator", "admin"))
    add.add_argument("--data-dir", default=argparse.SUPPRESS, help="(may also be given here)")
    rm = sub.add_parser("remove", help="delete a user (its token stops working)")
    rm.add_argument("name")
    rm.add_argument("--data-dir", default=argparse.SUPPRESS)
    ls = sub.add_parser("list", help="list users and roles")
    ls.add_argument("--data-dir", default=argparse.SUPPRESS)
    users.set_defaults(handler=_users)
