"""``shapespace serve``: the REST API (uvicorn) and the viser viewer in one process."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve",
        help="serve the REST API and the 3-D viewer",
        description="Start the REST API (OpenAPI docs at /docs) and the viser viewer on the "
        "models in --models (default: the shipped models/). Binds 127.0.0.1 unless --host says "
        "otherwise.",
    )
    p.add_argument("--models", type=Path, default=None, help="folder of model folders")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="API port (default 8000; 0 = any)")
    p.add_argument("--viewer-port", type=int, default=8080, help="viewer port (default 8080)")
    p.add_argument("--no-viewer", action="store_true", help="do not start the viewer")
    p.add_argument("--default-model", default="mug", metavar="NAME",
                   help="model a new viewer tab shows (default mug; the first by name if absent)")
    p.add_argument("--fits", type=int, default=2, help="concurrent fit workers (default 2)")
    p.add_argument("--fit-timeout", type=float, default=30.0, help="seconds per fit (default 30)")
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
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import socket

    import uvicorn
    from shapespace.app.api import DEFAULT_MODELS_DIR, create_app
    from shapespace.core.errors import InvalidInputError

    models = args.models if args.models is not None else DEFAULT_MODELS_DIR
    if not models.is_dir():
        raise FileNotFoundError(f"models folder {models} does not exist")
    for flag, value in (("--fits", args.fits), ("--port", args.port)):
        if value < 0 or (flag == "--fits" and value < 1):
            raise SystemExit(f"shapespace serve: error: {flag} must be positive")
    # bind first so that the printed URL has the real port (also for --port 0)
    family = socket.AF_INET6 if ":" in args.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((args.host, args.port))
    except OSError as exc:
        sock.close()
        raise InvalidInputError(f"cannot listen on {args.host}:{args.port}: {exc}") from None
    port = sock.getsockname()[1]
    shown = f"[{args.host}]" if ":" in args.host else args.host

    def announce(app: object) -> None:
        print(
            f"shapespace API:    http://{shown}:{port}/  (docs: http://{shown}:{port}/docs)",
            flush=True,
        )
        vport = app.state.viewer_port  # type: ignore[attr-defined]
        if vport is not None:
            print(f"shapespace viewer: http://{shown}:{vport}/", flush=True)
        else:
            print("shapespace viewer: not running", flush=True)

    app = create_app(
        models,
        viewer_port=None if args.no_viewer else args.viewer_port,
        viewer_host=args.host,
        max_body_bytes=int(args.max_body_mb * 1024 * 1024),
        max_concurrent_fits=args.fits,
        fit_timeout_s=args.fit_timeout,
        queue_timeout_s=args.queue_timeout,
        default_model=args.default_model,
        on_started=announce,
    )
    config = uvicorn.Config(
        app, log_level=args.log_level, ws_max_size=64 * 1024 * 1024, timeout_graceful_shutdown=5
    )
    server = uvicorn.Server(config)
    server.run(sockets=[sock])
    return 0
