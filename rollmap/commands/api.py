"""``rollmap api``: the HTTP API (FastAPI under uvicorn), talking to the mapper over Zenoh."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    from services.logging_setup import add_logging_args
    from services.zenoh_config import add_zenoh_args

    p = subparsers.add_parser(
        "api",
        help="serve the HTTP API (map, robots, runs, stats; OpenAPI docs at /docs)",
        description="Serve the versioned HTTP API. It keeps no database: the map comes from the "
        "mapper's Zenoh queryables, robots from liveliness tokens and their publications.",
    )
    add_zenoh_args(p, "client")
    p.add_argument("--host", default="127.0.0.1", help="HTTP listen address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080, help="HTTP port (default 8080)")
    p.add_argument("--query-timeout", type=float, default=None,
                   help="seconds to wait for the mapper before answering 503 (default 2)")
    p.add_argument("--offline-debounce", type=float, default=None,
                   help="seconds a robot's liveliness token may be gone before it is offline (default 1.5)")
    add_logging_args(p)
    p.set_defaults(func=run, stops_on_signal=True)


def run(args: argparse.Namespace) -> int:
    import signal
    import sys

    import uvicorn

    from services.api.app import create_app
    from services.api.settings import ApiSettings
    from services.logging_setup import configure_from_args
    from services.security import CredentialsError
    from services.zenoh_config import ZenohConfigError

    configure_from_args("api", args)
    overrides = {
        "zenoh_connect": None if args.connect is None else ",".join(args.connect),
        "zenoh_config_file": args.zenoh_config,
        "zenoh_credentials_file": args.zenoh_credentials,
        "query_timeout_s": args.query_timeout,
        "offline_debounce_s": args.offline_debounce,
    }
    settings = ApiSettings(**{k: v for k, v in overrides.items() if v is not None})
    try:  # not in the app's lifespan, where uvicorn makes a bad file a traceback
        app = create_app(settings)  # reads the Zenoh config, the Zenoh credentials and the API token files
    except (CredentialsError, ZenohConfigError) as exc:
        print(f"rollmap api: {exc}", file=sys.stderr)
        return 2
    # uvicorn stops on SIGTERM, then raises it again under the handler that was there before it; the
    # default one would end a cleanly stopped API with -15 (a failure to Docker and systemd), this one with 0
    signal.signal(signal.SIGTERM, lambda *_: None)
    uvicorn.run(app, host=args.host, port=args.port, log_config=None, access_log=False, timeout_graceful_shutdown=5)
    return 0
