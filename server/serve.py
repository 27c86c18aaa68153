"""``reflex-station serve`` (the station server) and ``reflex-station users`` (tokens and roles)."""

from __future__ import annotations

import argparse
import gc
import os
from pathlib import Path
from typing import Any

from server.cli import EXIT_OK, fail

DEFAULT_DATA_DIR = "station-data"


def _serve(args: argparse.Namespace) -> int:
    from controller.config_loader import ConfigError
    from server.auth import OWNER_NAME, USERS_FILE, AuthError, UserStore, is_loopback

    problem = _port_problem(args)
    if problem:
        return fail("serve", problem)
    data_dir = Path(args.data_dir)
    # Everything the station writes (index, keys, datasets, step logs) is for this user only.
    os.umask(0o077)
    store = UserStore(data_dir / USERS_FILE)
    try:
        owner_token = store.ensure_owner()
        names = [p.name for p in store.principals()]
        login_name = OWNER_NAME if OWNER_NAME in names else None
        code = store.issue_login_code(login_name) if login_name else None
    except (AuthError, OSError) as exc:
        return fail("serve", str(exc))
    try:
        settings = _settings(args)
    except (ConfigError, OSError, ValueError) as exc:
        return fail("serve", str(exc))

    try:
        sock = _listen_socket(args.host, args.port)
    except OSError as exc:
        return fail("serve", f"cannot listen on {args.host}:{args.port}: {exc.strerror or exc}")

    import uvicorn

    from server.app import create_app

    app = create_app(settings)
    # Everything imported so far lives for the whole process: move it out of the collector's reach so
    # a full collection scans only what the station makes later. Without this a gen-2 collection of
    # the ~150k import-time objects stops every thread for 100-650 ms on a small machine, which ages
    # the tactile metrics past the reflex's staleness horizon.
    gc.collect()
    gc.freeze()
    shown = "127.0.0.1" if args.host in ("0.0.0.0", "::", "") else args.host
    base = f"http://{shown if ':' not in shown else f'[{shown}]'}:{args.port}"
    lines = [f"Reflex Station console: {base}/console  (data: {data_dir.resolve()})"]
    if owner_token is not None:
        lines.append(f"created user {OWNER_NAME!r} (operator, admin); its token, shown once: {owner_token}")
    if code is not None:
        lines.append(f"sign in (one-time link, valid 24 h): {base}/login#code={code}")
    else:
        lines.append("sign in: `reflex-station users login NAME` prints a one-time link")
    if not is_loopback(args.host):
        lines.append(f"warning: listening on {args.host} over plain HTTP; sessions and tokens cross the "
                     "network unencrypted")

    class _Server(uvicorn.Server):
        async def startup(self, sockets: Any = None) -> None:
            await super().startup(sockets)
            if self.started:  # the station runs and the socket accepts: only now are the URLs true
                print("\n".join(lines), flush=True)

    config = uvicorn.Config(app, log_level=args.log_level, ws="websockets-sansio")
    server = _Server(config)
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
    if not server.started:
        return fail("serve", "the station did not start (see the log above)")
    return EXIT_OK


def _port_problem(args: argparse.Namespace) -> str | None:
    """Why ``--port`` / ``--viewer-port`` cannot be used (before anything starts), or None."""
    if not 1 <= args.port <= 65535:
        return f"--port {args.port}: must be 1..65535"
    viewer = getattr(args, "viewer_port", None)
    if viewer is None and args.port == 65535:
        return ("--port 65535 leaves no default --viewer-port (--port + 1); "
                "give --viewer-port N, or 0 to disable the 3D view")
    if viewer is not None and not 0 <= viewer <= 65535:
        return f"--viewer-port {viewer}: must be 0 (disabled) or 1..65535"
    if viewer is not None and viewer == args.port:
        return f"--viewer-port {viewer} is the HTTP --port; choose another (or 0 to disable the 3D view)"
    return None


def _listen_socket(host: str, port: int) -> Any:
    """Bind before the station starts, so a taken port is a one-line error, not a traceback."""
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    sock.set_inheritable(True)
    return sock


def _settings(args: argparse.Namespace) -> Any:
    from server.app import ServerSettings
    from server.runtime import OnStop, RuntimeConfig

    station_kwargs: dict[str, Any] = {}
    if args.config:
        from controller.station_config import load_station_config

        station_kwargs["station"] = load_station_config(args.config)
    runtime = RuntimeConfig(data_dir=Path(args.data_dir), on_stop=OnStop(args.on_stop), **station_kwargs)
    from server.auth import is_loopback
    from server.security import GuardConfig

    hosts = tuple(getattr(args, "allowed_host", None) or ())
    if not is_loopback(args.host) and args.host not in ("0.0.0.0", "::", ""):
        hosts += (args.host,)
    origins = tuple(getattr(args, "allowed_origin", None) or ())
    guard = GuardConfig(allowed_hosts=hosts, allowed_origins=origins)
    return ServerSettings(runtime=runtime, guard=guard.validate(), viewer=_viewer_config(args),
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
            print(f"created {'+'.join(args.role)} {args.name!r}; token (shown once, store it safely):")
            print(token)
        elif args.users_command == "login":
            code = store.issue_login_code(args.name)
            print(f"one-time sign-in link for {args.name!r} (valid 24 h): "
                  f"http://127.0.0.1:{args.port}/login#code={code}")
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
        "Binds 127.0.0.1 by default. Authentication is always on: the first start creates the user "
        "'owner' (operator and admin) and every start prints a one-time sign-in link.",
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
        "--allowed-host", action="append", metavar="NAME",
        help="another Host name the station answers to (besides loopback and --host); repeatable",
    )
    serve.add_argument(
        "--allowed-origin", action="append", metavar="URL",
        help="another browser origin (scheme://host:port) allowed to change state; repeatable",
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
    add.add_argument("--role", required=True, action="append", choices=("operator", "annotator", "admin"),
                     help="repeat to combine operator and admin (an annotator holds no other role)")
    add.add_argument("--data-dir", default=argparse.SUPPRESS, help="(may also be given here)")
    login = sub.add_parser("login", help="print a one-time sign-in link for a user's browser")
    login.add_argument("name")
    login.add_argument("--port", type=int, default=8000, help="the station's port (default: %(default)s)")
    login.add_argument("--data-dir", default=argparse.SUPPRESS)
    rm = sub.add_parser("remove", help="delete a user (its token stops working)")
    rm.add_argument("name")
    rm.add_argument("--data-dir", default=argparse.SUPPRESS)
    ls = sub.add_parser("list", help="list users and roles")
    ls.add_argument("--data-dir", default=argparse.SUPPRESS)
    users.set_defaults(handler=_users)
