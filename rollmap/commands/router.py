"""``rollmap router``: a Zenoh router in a plain Python process.

Robots, the mapper and the API are Zenoh clients; they meet here. The router holds no data: it routes
and timestamps samples. It runs until SIGINT/SIGTERM and then closes its session cleanly. With
``--metrics-port`` it serves Prometheus metrics: its uptime and process figures, and the Zenoh
sessions (transports) and links it holds, by the remote side's kind (client, peer, router).
"""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    from services.logging_setup import add_logging_args
    from services.process_metrics import add_metrics_args
    from services.zenoh_config import add_zenoh_args

    parser = subparsers.add_parser("router", help="run the fleet's Zenoh router", description=__doc__)
    add_zenoh_args(parser, "router")
    add_metrics_args(parser)
    add_logging_args(parser)
    parser.set_defaults(func=run, stops_on_signal=True)


def run(args: argparse.Namespace) -> int:
    import logging
    import sys

    import zenoh

    from services.logging_setup import configure_from_args
    from services.process_metrics import MetricsEndpoint
    from services.signals import stop_on_signals
    from services.zenoh_config import DEFAULT_ENDPOINT, config_file_source, config_from_args, init_zenoh_log, \
        zenoh_error_text

    configure_from_args("router", args)
    log = logging.getLogger("rollmap.router")
    try:
        config = config_from_args(args, "router")
    except ValueError as exc:  # an unusable --zenoh-config or --zenoh-users file (ZenohConfigError, CredentialsError)
        print(f"rollmap router: {exc}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    init_zenoh_log("warn")
    try:
        with MetricsEndpoint(args, "router") as process, zenoh.open(config) as session:
            log.info("router ready, zid %s, listening on %s%s", session.zid(), args.listen or "default",
                     "" if process is None else f", metrics on port {args.metrics_port}")
            if process is None:
                stop.wait()
            else:
                metrics = RouterMetrics(session)
                while not stop.wait(1.0):
                    metrics.update()
            log.info("router stopping")
    except OSError as exc:  # a metrics port it cannot bind
        print(f"rollmap router: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:  # an endpoint it cannot listen on (bad port, address in use), its own or the file's
        where = config_file_source(args.zenoh_config) or f"--listen {', '.join(args.listen or [DEFAULT_ENDPOINT])}"
        print(f"rollmap router: cannot start ({where}): {zenoh_error_text(exc)}", file=sys.stderr)
        return 2
    return 0


class RouterMetrics:
    """The router's gauges in `services.metrics.REGISTRY`, refreshed once a second by `run` (the
    process figures are the `MetricsEndpoint`'s own)."""

    KINDS = ("client", "peer", "router")

    def __init__(self, session) -> None:
        from services.metrics import REGISTRY

        self.session = session
        self.sessions = REGISTRY.gauge("rollmap_router_sessions", "Zenoh sessions (transports) open, by remote kind")
        self.links = REGISTRY.gauge("rollmap_router_links", "Zenoh links (e.g. TCP connections) open")
        self.update()

    def update(self) -> None:
        kinds = [str(t.whatami).lower() for t in self.session.info.transports()]
        for kind in self.KINDS:
            self.sessions.set(kinds.count(kind), kind=kind)
        self.links.set(len(list(self.session.info.links())))
