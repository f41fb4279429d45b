"""``rollmap mapper``: fuse every robot's terrain observations into the persistent fleet map.

Subscribes to ``rollmap/robots/*/observation``, applies each observation once (by robot, run and
seq) into a sparse grid stored in SQLite (WAL), answers the ``rollmap/map/q/...`` queries and
publishes ``rollmap/map/updates``. Safe to SIGKILL: a restart resumes from the database.
"""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    from services.logging_setup import add_logging_args
    from services.zenoh_config import add_zenoh_args

    parser = subparsers.add_parser("mapper", help="run the fleet map fusion service", description=__doc__)
    parser.add_argument("--db", default="./rollmap-data/map.sqlite", help="SQLite map file (created if absent)")
    parser.add_argument("--resolution", type=float, default=0.25, help="cell size in metres (new maps only)")
    parser.add_argument(
        "--drift-reference-m", type=float, default=200.0,
        help="d0 in w = 1/(1+(d/d0)^2), d = distance since the last absolute fix",
    )
    parser.add_argument(
        "--drift-max-m", type=float, default=1000.0, help="observations beyond this distance since a fix are discarded"
    )
    parser.add_argument("--max-batch", type=int, default=2000, help="observations applied per SQLite transaction")
    add_zenoh_args(parser, "client")
    add_logging_args(parser)
    parser.set_defaults(func=run, stops_on_signal=True)


def run(args: argparse.Namespace) -> int:
    from services.logging_setup import configure_from_args
    from services.mapper.service import MapperSettings, run_mapper
    from services.zenoh_config import config_from_args

    configure_from_args("mapper", args)
    try:
        settings = MapperSettings(
            db_path=args.db,
            resolution_m=args.resolution,
            drift_reference_m=args.drift_reference_m,
            drift_max_m=args.drift_max_m,
            max_batch=args.max_batch,
        )
        config = config_from_args(args, "client")
    except ValueError as exc:  # the settings, or an unusable --zenoh-config or --zenoh-credentials file
        print(f"rollmap mapper: {exc}", file=sys.stderr)
        return 2
    return run_mapper(settings, config)
