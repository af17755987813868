"""``shapespace serve``: the REST API (uvicorn) and the viser viewer in one process.

The API and the viewer do not know each other (they meet only in ``app.service``); this command
wires them: one Service, the FastAPI app over it, and the viewer as a companion of the app's
lifespan (started after the service, stopped on shutdown before the service closes).
``--live-source`` gives the service its live source (a RealSense camera, or a recording
replayed as one), which the viewer's Complete tab fits frame after frame (Live camera).
"""

from __future__ import annotations

import argparse
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fastapi import FastAPI
    from shapespace.app.api import Companion
    from shapespace.app.service import Service


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve",
        help="serve the REST API and the 3-D viewer",
        description="Start the REST API (OpenAPI docs at /docs) and the viser viewer on the "
        "shipped models overlaid by the user's models folder (--models, else $SHAPESPACE_MODELS, "
        "else the platform's user data folder, e.g. ~/.local/share/shapespace/models): grasp "
        "edits and trained models are written there, never into the shipped models. Binds "
        "127.0.0.1 unless --host says otherwise.",
    )
    p.add_argument("--models", type=Path, default=None, metavar="DIR",
                   help="the user's models folder (edits and trained models go here; a model "
                   "here replaces the shipped one of the same name). Default: "
                   "$SHAPESPACE_MODELS, else the platform's user data folder")
    p.add_argument("--no-shipped", action="store_true",
                   help="serve only the models in the user's folder, not the shipped ones")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="API port (default 8000; 0 = any)")
    p.add_argument("--viewer-port", type=int, default=8080, help="viewer port (default 8080)")
    p.add_argument("--no-viewer", action="store_true", help="do not start the viewer")
    p.add_argument("--default-model", default="mug", metavar="NAME",
                   help="model a new viewer tab shows (default mug; the first by name if absent)")
    p.add_argument("--fits", type=int, default=2, help="concurrent fit workers (default 2)")
    p.add_argument("--fit-timeout", type=float, default=30.0, help="seconds per fit (default 30)")
    p.add_argument("--trial-timeout", type=float, default=120.0,
                   help="seconds per grasp trial, decomposition included (default 120)")
    p.add_argument(
        "--queue-timeout",
        type=float,
        default=30.0,
        help="seconds a fit request waits for a free worker before 503 (default 30)",
    )
    p.add_argument(
        "--max-body-mb", type=float, default=64.0, help="request body limit in MiB (default 64)"
    )
    p.add_argument("--log-level", default="info", help="uvicorn log level (default info)")
    g = p.add_argument_group("trust and bounds (see the README: what the service trusts)")
    g.add_argument(
        "--token",
        default=None,
        help="require 'Authorization: Bearer TOKEN' on every request but the public pages "
        "(default: the SHAPESPACE_TOKEN environment variable; required when --host is not "
        "loopback)",
    )
    g.add_argument("--allowed-host", action="append", default=[], metavar="HOST",
                   help="also answer requests whose Host header is HOST (repeatable)")
    g.add_argument("--allowed-origin", action="append", default=[], metavar="ORIGIN",
                   help="also accept state-changing requests from ORIGIN, e.g. "
                   "http://robot.lan:3000 (repeatable)")
    g.add_argument("--cors-origin", action="append", default=[], metavar="ORIGIN",
                   help="send CORS headers to ORIGIN (repeatable; default none: CORS off)")
    g.add_argument("--viewer-host", default=None,
                   help="address of the viewer (default: --host when it is loopback, else "
                   "127.0.0.1: the viewer has no token check)")
    g.add_argument("--jobs", type=Path, default=None, metavar="DIR",
                   help="keep training job records in DIR across restarts (default: a private "
                   "temporary folder)")
    g.add_argument("--fit-memory-mb", type=int, default=2048,
                   help="address-space bound of each fit worker in MiB (default 2048)")
    g.add_argument("--train-timeout", type=float, default=1800.0,
                   help="seconds per training job (default 1800)")
    g.add_argument("--train-memory-mb", type=int, default=4096,
                   help="address-space bound of each training process in MiB (default 4096)")
    g.add_argument("--head-timeout", type=float, default=10.0,
                   help="seconds a client has to send a request's head (default 10)")
    g.add_argument("--body-timeout", type=float, default=30.0,
                   help="seconds a request body may stall before 408 (default 30)")
    v = p.add_argument_group(
        "live feed (the viewer's Complete tab, Live camera: the source is chosen here, never "
        "by a client)")
    v.add_argument("--live-source", metavar="realsense|BAG", default=None,
                   help="'realsense': the first Intel RealSense camera (pip install "
                   "'shapespace[realsense]'; needs --camera-pose); else a recording (ROS 1 "
                   ".bag, ROS 2 bag folder or .db3, .mcap) replayed at its own rate as if it "
                   "were a camera (needs --depth-topic, --info-topic, --base-frame)")
    v.add_argument("--camera-pose", metavar="FILE",
                   help="the camera's fixed pose in --base-frame (JSON: 4x4, or position + "
                   "quaternion [w, x, y, z]); with --live-source realsense")
    v.add_argument("--depth-topic", help="a recording's depth Image topic (16UC1 mm / 32FC1 m)")
    v.add_argument("--info-topic", help="a recording's CameraInfo topic")
    v.add_argument("--mask-topic", default=None, help="a recording's mask Image topic")
    v.add_argument("--base-frame", default=None,
                   help="the tf frame results are drawn in (a recording: required; "
                   "realsense: default base_link)")
    v.add_argument("--tolerance", type=float, default=None, metavar="S",
                   help="how far apart (seconds) a recording's paired stamps may be "
                   "(default 0.02)")
    v.add_argument("--live-speed", type=float, default=None, metavar="X",
                   help="a recording's replay speed (default 1: its own rate)")
    v.add_argument("--live-loop", action="store_true",
                   help="replay a recording from its start again when it ends")
    p.set_defaults(func=run)


def live_source(args: argparse.Namespace) -> Any:
    """The ``LiveSource`` of ``--live-source`` (``None`` without), checked now: a
    recording's topics and first frame, a camera pose file (``InvalidInputError``)."""
    from shapespace.app.cli import read_camera_pose
    from shapespace.app.service import LiveSource
    from shapespace.core.errors import InvalidInputError

    def given(flag: str) -> bool:
        return getattr(args, flag, None) not in (None, False)

    if args.live_source is None:
        for flag in ("camera_pose", "depth_topic", "info_topic", "mask_topic", "base_frame",
                     "tolerance", "live_speed", "live_loop"):
            if given(flag):
                raise InvalidInputError(f"--{flag.replace('_', '-')} belongs to --live-source")
        return None
    if args.live_source == "realsense":
        for flag in ("depth_topic", "info_topic", "mask_topic", "tolerance", "live_speed",
                     "live_loop"):
            if given(flag):
                raise InvalidInputError(f"--{flag.replace('_', '-')} belongs to a recording "
                                        "(--live-source BAG), not to a RealSense camera")
        if not args.camera_pose:
            raise InvalidInputError("--live-source realsense needs --camera-pose FILE (a live "
                                    "camera has no tf)")
        return LiveSource.realsense(read_camera_pose(args.camera_pose),
                                    args.base_frame or "base_link")
    from shapespace.core.robot.recordings import FrameTopics

    if args.camera_pose is not None:
        raise InvalidInputError("--camera-pose belongs to --live-source realsense (a "
                                "recording's camera poses come from its tf)")
    missing = [f for f, v in (("--depth-topic", args.depth_topic),
                              ("--info-topic", args.info_topic),
                              ("--base-frame", args.base_frame)) if not v]
    if missing:
        raise InvalidInputError(f"--live-source {args.live_source}: a recording needs "
                                f"{', '.join(missing)}")
    topics = FrameTopics(args.depth_topic, args.info_topic, args.base_frame, args.mask_topic)
    source = LiveSource.recording(
        args.live_source, topics,
        tolerance_s=0.02 if args.tolerance is None else args.tolerance,
        speed=1.0 if args.live_speed is None else args.live_speed, loop=args.live_loop)
    source.check()
    return source


def viewer_companion(host: str = "127.0.0.1", port: int = 8080) -> Companion:
    """A ``create_app`` companion that runs the viser viewer on ``host:port`` (0 = any free
    port) over the app's service for the app's lifetime. While it runs,
    ``app.state.viewer_port`` is the bound port (reported by ``/health``) and
    ``app.state.viewer`` the ``ViewerHandle`` (its tab sessions); both are ``None`` after."""

    @contextmanager
    def run_viewer(app: FastAPI, service: Service) -> Iterator[Any]:
        from shapespace.app.viewer import start_viewer
        from shapespace.app.viewer.origin import install_origin_check

        handle = start_viewer(service, host=host, port=port)
        # the viewer's WebSocket accepts only its own origin (and loopback Host names when
        # bound to loopback): a web page elsewhere cannot drive it
        install_origin_check(handle.server, host, int(handle.port))
        app.state.viewer_port = int(handle.port)
        app.state.viewer = handle
        # a model trained by the CLI into the user's folder joins the tabs' model lists
        unwatch = service.watch_models()
        try:
            yield handle
        finally:
            unwatch()
            handle.stop()
            app.state.viewer_port = None
            app.state.viewer = None

    return run_viewer


def create_serving_app(
    models_dir: Path | str | None = None,
    *,
    viewer_port: int | None = 8080,
    viewer_host: str = "127.0.0.1",
    **app_kwargs: Any,
) -> FastAPI:
    """What ``shapespace serve`` runs: ``create_app(models_dir, **app_kwargs)`` with the viewer
    beside it on ``viewer_host:viewer_port`` (``None``: no viewer)."""
    from shapespace.app.api import create_app

    companions = [] if viewer_port is None else [viewer_companion(viewer_host, viewer_port)]
    app = create_app(models_dir, companions=companions, **app_kwargs)
    app.state.viewer = None
    return app


def listen_socket(host: str, port: int) -> socket.socket:
    """The API's listening socket on ``host:port`` (``0``: any free port), bound, with
    ``TCP_NODELAY`` on every connection it accepts.

    Without it, every request after the first on a kept-alive connection (a robot's
    ``requests.Session`` or ``httpx.Client``) waited ~40 ms: the response went out in two
    writes, Nagle's algorithm held the second until the client acknowledged the first, and
    the client delays its acknowledgements by 40 ms. asyncio sets the option on a connection
    only when its socket says protocol ``IPPROTO_TCP``, and a socket opened as
    ``socket(family, SOCK_STREAM)`` (and what it accepts) says 0: so the protocol is given,
    and the option is set here too, which accepted connections inherit on Linux."""
    from shapespace.core.errors import InvalidInputError

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        shown = f"[{host}]" if ":" in host else host
        raise InvalidInputError(f"cannot listen on {shown}:{port}: {exc}") from None
    return sock


def run(args: argparse.Namespace) -> int:
    import logging
    import os

    import uvicorn
    from shapespace.app.api.guard import LOOPBACK_HOSTS, is_loopback
    from shapespace.app.api.transport import uvicorn_config_kwargs
    from shapespace.app.service.user_data import shipped_models_dir, user_models_dir

    # the service's own log lines (refusals, disconnects, timeouts) beside uvicorn's
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(levelname)-9s %(name)s: %(message)s"))
    shapespace_log = logging.getLogger("shapespace")
    shapespace_log.addHandler(handler)
    shapespace_log.setLevel(args.log_level.upper() if args.log_level.upper() in (
        "DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL") else "INFO")
    shapespace_log.propagate = False

    token = args.token or os.environ.get("SHAPESPACE_TOKEN") or None
    loopback = is_loopback(args.host)
    if not loopback and not token:
        raise SystemExit(
            f"shapespace serve: error: --host {args.host} is reachable from other machines: "
            "set --token TOKEN (or SHAPESPACE_TOKEN) so that only clients holding it can use "
            "the API"
        )
    viewer_host = args.viewer_host or (args.host if loopback else "127.0.0.1")

    # an explicit --models must exist (a typo must not silently serve an empty folder); the
    # default user folder is made on the first write
    models = args.models if args.models is not None else user_models_dir()
    if args.models is not None and not models.is_dir():
        raise FileNotFoundError(f"models folder {models} does not exist")
    for flag, value in (("--fits", args.fits), ("--port", args.port)):
        if value < 0 or (flag == "--fits" and value < 1):
            raise SystemExit(f"shapespace serve: error: {flag} must be positive")
    live = live_source(args)
    if live is not None and live.kind == "realsense":
        import importlib.util

        if importlib.util.find_spec("pyrealsense2") is None:
            print("note: the live feed needs pyrealsense2 (pip install 'shapespace[realsense]');"
                  " the viewer says so when it is started", flush=True)
    # bind first so that the printed URL has the real port (also for --port 0)
    sock = listen_socket(args.host, args.port)
    try:  # closed however the service ends (a bad option below, Ctrl-C)
        port = sock.getsockname()[1]
        shown = f"[{args.host}]" if ":" in args.host else args.host

        def announce(app: object) -> None:
            print(
                f"shapespace API:    http://{shown}:{port}/  (docs: http://{shown}:{port}/docs)",
                flush=True,
            )
            vport = app.state.viewer_port  # type: ignore[attr-defined]
            if vport is not None:
                vshown = f"[{viewer_host}]" if ":" in viewer_host else viewer_host
                print(f"shapespace viewer: http://{vshown}:{vport}/", flush=True)
                if live is not None:
                    print(f"live feed (Complete tab, Live camera): {live.describe()}", flush=True)
            else:
                print("shapespace viewer: not running", flush=True)

        app = create_serving_app(
            models,
            shipped_dir=None if args.no_shipped else shipped_models_dir(),
            viewer_port=None if args.no_viewer else args.viewer_port,
            viewer_host=viewer_host,
            max_body_bytes=int(args.max_body_mb * 1024 * 1024),
            body_timeout_s=args.body_timeout,
            # on loopback only loopback names (DNS rebinding); beyond it the token guards
            allowed_hosts=[*LOOPBACK_HOSTS, *args.allowed_host] if loopback else (
                args.allowed_host or None
            ),
            allowed_origins=args.allowed_origin,
            cors_origins=args.cors_origin,
            token=token,
            jobs_dir=args.jobs,
            fit_memory_mb=args.fit_memory_mb,
            train_timeout_s=args.train_timeout,
            train_memory_mb=args.train_memory_mb,
            max_concurrent_fits=args.fits,
            fit_timeout_s=args.fit_timeout,
            trial_timeout_s=args.trial_timeout,
            queue_timeout_s=args.queue_timeout,
            default_model=args.default_model,
            live_source=live,
            on_started=announce,
        )
        config = uvicorn.Config(
            app,
            log_level=args.log_level,
            ws_max_size=64 * 1024 * 1024,
            timeout_graceful_shutdown=5,
            **uvicorn_config_kwargs(args.head_timeout),
        )
        server = uvicorn.Server(config)
        server.run(sockets=[sock])
    finally:
        sock.close()
    return 0
