"""The single ``rollmap`` command.

Each subcommand lives in its own module under ``rollmap.commands`` and exposes
``register(subparsers)``, which declares its arguments and sets ``func``.
Registration must stay cheap (no numpy/zenoh imports at module level) so that
``rollmap --help`` answers at once; heavy imports go inside the command body.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys

# Every rollmap process works on one robot stream or one small fit at a time; BLAS thread pools
# only oversubscribe the cores that the fleet's other processes need (measured: the window
# cutoff fits took 40x longer on a loaded 2-core machine). Set before numpy is first imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from rollmap import __version__

COMMAND_MODULES = [
    # on the robot's data: simulate, estimate, calibrate, reproduce the paper, real-robot data
    "sim",
    "estimate",
    "calibrate",
    "paper",
    "dataset",
    # the fleet services and their tools
    "up",
    "router",
    "mapper",
    "robot",
    "api",
    "evaluate",
    "secrets",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rollmap",
        description="Fleet terrain mapping from motor current and encoder counts (DOB/RTOB).",
    )
    parser.add_argument("--version", action="version", version=f"rollmap {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f"rollmap.commands.{name}").register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    from rollmap.supervised import die_with_supervisor

    die_with_supervisor()
    args = build_parser().parse_args(argv)
    service = getattr(args, "stops_on_signal", False)
    if service:
        # SIGTERM raises KeyboardInterrupt like SIGINT until the service installs its own handlers
        # (`services.signals`): a stop that comes while it still imports (a part that ``rollmap up``
        # started again as the fleet stops) ends it as cleanly as one that comes later.
        signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        # A service's SIGINT is its normal stop (exit 0), whenever it comes; a tool's is Ctrl-C (130).
        return 0 if service else 130


if __name__ == "__main__":
    sys.exit(main())
