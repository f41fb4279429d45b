"""``rollmap robot``: one robot's estimator service (a simulated twin, a replayed log or a live
stream of log rows) on Zenoh."""

from __future__ import annotations

import argparse

from rollmap.argtypes import non_negative_float, positive_float

DEFAULT_CLASSIFIER = "rich"
"""``--classifier`` when not given: what `rollmap up`'s robots classify with, so `up` checks its library with it."""


def _triple(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected x,y,yaw (three numbers), got '{text}'")
    try:
        return tuple(float(p) for p in parts)  # type: ignore[return-value]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers x,y,yaw, got '{text}'") from None


def _bounds(text: str) -> tuple[float, float, float, float]:
    parts = text.split(",")
    try:
        x0, y0, x1, y1 = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x0,y0,x1,y1 (four numbers), got '{text}'") from None
    if not (x0 < x1 and y0 < y1):
        raise argparse.ArgumentTypeError(f"expected x0 < x1 and y0 < y1, got '{text}'")
    return x0, y0, x1, y1


def register(subparsers: argparse._SubParsersAction) -> None:
    from services.logging_setup import add_logging_args
    from services.process_metrics import add_metrics_args
    from services.zenoh_config import add_zenoh_args

    p = subparsers.add_parser(
        "robot",
        help="run one robot's estimator service (simulated twin, replayed log or live stream)",
        description="Estimate rolling torque, pose and terrain for one robot and publish TorqueBatch, "
        "Pose, TerrainObservation and RobotStatus under rollmap/robots/ID/, with a liveliness token "
        "while it runs. --start-pose is the map->odom transform (where the robot starts in the map).",
    )
    p.add_argument("--id", required=True, dest="robot_id", help="robot id, e.g. r1 ([a-z0-9][a-z0-9_-]{0,31})")
    p.add_argument("--run-id", default=None,
                   help="run id (default ID-UTC timestamp to the millisecond); a sim or live run refuses one its "
                        "outbox already holds, a replay of the same log may repeat one (nothing is counted twice)")
    p.add_argument("--source", choices=["sim", "replay", "live"], default="sim",
                   help="sim: the digital twin drives a mission; replay: a recorded log; live: log rows "
                   "as the robot sends them (--live-input)")
    p.add_argument("--log", default=None, help="robot log to replay (CSV or .rmlog; --source replay)")
    p.add_argument("--live-input", default=None, metavar="SPEC",
                   help="--source live: '-' (standard input), a serial device, FIFO or file path, or "
                   "tcp:HOST:PORT to connect to; the robot log format, CSV or .rmlog, unpaced")
    p.add_argument("--profile", default=None, help="robot profile TOML (default: the shipped paper_ddr)")
    p.add_argument("--world", default=None,
                   help="world TOML for the twin, or a terrain name for that terrain everywhere "
                   "(default: the twin's default world)")
    p.add_argument("--terrains", default=None, help="terrain catalogue TOML for the twin")
    p.add_argument("--mission", default=None, help="mission TOML for the twin (default: a generated one)")
    p.add_argument("--pattern", choices=["lawnmower", "random"], default="lawnmower",
                   help="generated mission: lawnmower lanes over --area, or random straights in it")
    p.add_argument("--area", type=_bounds, default=None,
                   help="x0,y0,x1,y1 the generated mission covers (default: the world's regions' bounds)")
    p.add_argument("--speed", type=positive_float, default=0.5, help="generated mission speed, m/s (default 0.5)")
    p.add_argument("--lane-spacing", type=positive_float, default=4.0, help="lawnmower lane spacing, m (default 4)")
    p.add_argument("--start-pose", type=_triple, default=None,
                   help="x,y,yaw: map->odom, the start pose in the map (default: where the generated "
                   "mission starts; 0,0,0 with --mission)")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="robot-time seconds to run (default: the whole mission or log; generated missions 600 s)")
    p.add_argument("--time-scale", type=non_negative_float, default=1.0,
                   help="robot seconds per wall second (default 1 = real time; 0 = as fast as possible)")
    p.add_argument("--seed", type=int, default=0, help="twin noise and random mission seed")
    p.add_argument("--library", default=None,
                   help="terrain library TOML (default: the shipped fleet library "
                   "services/estimator/libraries/twin_fleet.toml, calibrated on 2.5 s windows)")
    p.add_argument("--classifier", choices=["rich", "paper", "none"], default=DEFAULT_CLASSIFIER,
                   help="classification method; none publishes every window as 'unknown'")
    p.add_argument("--smooth", action="store_true",
                   help="smooth labels along the path (HMM forward filter; lags at terrain boundaries)")
    p.add_argument("--window-s", type=positive_float, default=None,
                   help="steady window length for observations, s (default 2.5; match the library's)")
    p.add_argument("--pose-rate", type=positive_float, default=20.0, help="pose publications per robot second (default 20)")
    p.add_argument("--outbox", default=None, metavar="PATH",
                   help="durable outbox SQLite file: observations are stored here before publishing and kept "
                   "until the mapper acknowledges them, also across restarts (default "
                   "./rollmap-data/outbox/ID.sqlite)")
    p.add_argument("--drain-timeout", type=non_negative_float, default=30.0, metavar="S",
                   help="at the end of the run, wait up to S seconds for the mapper to acknowledge the outbox "
                   "(default 30; a second Ctrl-C stops waiting); what stays pending is kept for the next start")
    add_metrics_args(p)
    add_zenoh_args(p, "client")
    add_logging_args(p)
    p.set_defaults(func=run, stops_on_signal=True)


def build_source(args, profile, stop):
    """(chunks iterator, start pose, mission description) for the chosen source; a live source
    ends when ``stop`` is set."""
    from pathlib import Path

    from services.estimator.fleet_missions import lawnmower_mission, random_mission, world_bounds
    from services.estimator.live import LiveInput, LiveLogDecoder, live_chunks, reject_counter
    from services.estimator.pipeline import current_ref_limit_a, encoder_jump_limit
    from services.estimator.service import replay_chunks, sim_chunks
    from services.estimator.twin import Twin, load_mission, load_terrains, load_world, uniform_world

    chunk_samples = max(1, round(0.05 / profile.timing.sample_period_s))  # 50 ms chunks
    if args.source == "live":
        if args.live_input is None:
            raise ValueError("--source live needs --live-input SPEC ('-', a path or tcp:HOST:PORT)")
        live_input = LiveInput(args.live_input)
        decoder = LiveLogDecoder(live_input.name, profile.timing.sample_period_s, encoder_jump_limit(profile),
                                 current_ref_limit_a(profile), on_reject=reject_counter(args.robot_id))
        return (live_chunks(live_input, decoder, chunk_samples, stop), args.start_pose or (0.0, 0.0, 0.0),
                f"live {live_input.name}")
    if args.source == "replay":
        if args.log is None:
            raise ValueError("--source replay needs --log FILE")
        if not Path(args.log).is_file():
            raise ValueError(f"{args.log}: no such log file")
        chunks = _replay_progress(replay_chunks(args.log, chunk_samples, profile), args.log)
        return chunks, args.start_pose or (0.0, 0.0, 0.0), f"replay {args.log}"
    terrains = load_terrains(args.terrains)
    world = uniform_world(args.world) if args.world in terrains.names else load_world(args.world)
    if args.mission is not None:
        mission = load_mission(args.mission)
        start = args.start_pose or (0.0, 0.0, 0.0)
    else:
        area = args.area or world_bounds(world)
        duration = args.duration or 600.0
        if args.pattern == "lawnmower":
            mission, start = lawnmower_mission(area, speed_mps=args.speed, lane_spacing_m=args.lane_spacing,
                                               duration_s=duration)
            start = args.start_pose or start
        else:
            start = args.start_pose or ((area[0] + area[2]) / 2, (area[1] + area[3]) / 2, 0.0)
            mission = random_mission(area, start, seed=args.seed, speed_mps=args.speed, duration_s=duration)
    twin = Twin(profile, mission, world=world, terrains=terrains, seed=args.seed, start_pose=start)
    return sim_chunks(twin, chunk_samples), start, mission.source


def _replay_progress(chunks, log_path: str):
    """A progress bar (samples replayed, rate) on stderr when it is a terminal; silent under ``up``."""
    import sys

    from tqdm import tqdm

    with tqdm(desc=f"replay {log_path}", unit="sample", unit_scale=True, file=sys.stderr, disable=None) as bar:
        for chunk in chunks:
            bar.update(len(chunk[0]))
            yield chunk


def _limited(chunks, duration_s: float | None):
    """Stop after ``duration_s`` seconds of robot time."""
    first = None
    for chunk in chunks:
        if isinstance(chunk, tuple) and len(chunk[0]):
            first = float(chunk[0][0]) if first is None else first
            if duration_s is not None and float(chunk[0][-1]) - first > duration_s:
                return
        yield chunk


def prepare(args: argparse.Namespace, stop):
    """(RobotRun, chunks, start pose, mission text); bad files raise ValueError/OSError naming them.
    ``stop`` (a threading.Event) ends a live source."""
    import datetime as dt

    from rollmap.commands.estimate import load_classifier
    from services.estimator.calibration import classifier_window_config
    from services.estimator.fleet_library import FLEET_LIBRARY
    from services.estimator.profile import load_profile
    from services.estimator.service import MAPPING_WINDOW_S, RobotConfig, RobotRun

    profile = load_profile(args.profile)
    now = dt.datetime.now(dt.timezone.utc)
    run_id = args.run_id or f"{args.robot_id}-{now:%Y%m%dT%H%M%S}.{now.microsecond // 1000:03d}Z"
    chunks, start, mission = build_source(args, profile, stop)
    config = RobotConfig(robot_id=args.robot_id, run_id=run_id, start_pose=start, mission=mission,
                         pose_rate_hz=args.pose_rate)
    classifier = None
    if args.classifier != "none":
        classifier = load_classifier(args.library or FLEET_LIBRARY, args.classifier, smooth=args.smooth)
    windows = classifier_window_config(args.window_s or MAPPING_WINDOW_S)
    return RobotRun(profile, config, classifier, window_config=windows), _limited(chunks, args.duration), start, mission


def _reused_run(outbox, run_id: str) -> str | None:
    """Why a new sim or live run cannot take ``run_id``, or None. Its seqs start at 0 again, so with a
    run id the outbox already holds every observation up to the acknowledged seq would be dropped as
    a duplicate (by the outbox, then by the mapper) without an error. Any acknowledgement counts, also
    one of intervals only (acknowledged up to seq -1: its seq 0 given up by a full outbox), whose seqs
    the mapper drops as well. A replay may repeat its run id: the same log gives the same
    observations, and that is what makes a replay idempotent."""
    acked, pending = outbox.acked_seq(run_id), outbox.pending_runs().get(run_id)
    if not outbox.acknowledged(run_id) and pending is None:
        return None
    if acked >= 0:
        held = f"acknowledged up to seq {acked}"
    else:
        held = "acknowledged above a gap" if pending is None else f"{pending[0]} unacknowledged"
    return (f"run id {run_id!r} already has observations in outbox {outbox.path} ({held}): a new run would "
            "start again at seq 0 and be dropped as duplicates; give it a new --run-id")


def run(args: argparse.Namespace) -> int:
    import logging
    import sqlite3
    import sys
    import threading
    from pathlib import Path

    from services.estimator.outbox import Outbox
    from services.estimator.service import serve
    from services.logging_setup import configure_from_args, log_context
    from services.process_metrics import MetricsEndpoint
    from services.signals import on_signals
    from services.zenoh_config import OpenInterrupted, config_from_args, open_session

    configure_from_args("robot", args)
    log = logging.getLogger("rollmap.robot")
    stop, abort = threading.Event(), threading.Event()
    try:
        config = config_from_args(args, "client")  # an unusable --zenoh-config or --zenoh-credentials file
        robot_run, chunks, start, mission = prepare(args, stop)
    except (ValueError, OSError) as exc:
        print(f"rollmap robot: {exc}", file=sys.stderr)
        return 2
    outbox_path = Path(args.outbox or Path("rollmap-data") / "outbox" / f"{args.robot_id}.sqlite")
    try:
        outbox = Outbox(outbox_path)
    except (OSError, sqlite3.Error) as exc:
        print(f"rollmap robot: outbox {outbox_path}: {exc}", file=sys.stderr)
        return 2
    reused = _reused_run(outbox, robot_run.config.run_id) if args.source != "replay" else None
    if reused:
        outbox.close()
        print(f"rollmap robot: {reused}", file=sys.stderr)
        return 2

    # the first stops the run, a second one stops waiting for acks
    on_signals(lambda _: (abort if stop.is_set() else stop).set())
    run_id = robot_run.config.run_id
    try:
        with log_context(robot_id=args.robot_id, run_id=run_id), MetricsEndpoint(args, "robot") as process, \
                open_session(config, stop) as session:
            log.info("robot %s run %s starting at map pose %s: %s (outbox %s%s)", args.robot_id, run_id,
                     start, mission, outbox_path, "" if process is None else f", metrics on port {args.metrics_port}")
            time_scale = 0.0 if args.source == "live" else args.time_scale  # a live stream paces itself
            serve(session, robot_run, chunks, outbox=outbox, time_scale=time_scale, stop=stop, abort=abort,
                  drain_timeout_s=args.drain_timeout)
    except OpenInterrupted as exc:  # Ctrl-C before any router answered: nothing ran, the outbox keeps its entries
        log.info("robot %s: %s", args.robot_id, exc)
    except (ValueError, OSError) as exc:
        # a bad log or an outbox it cannot write (`OutboxError`, naming the file; both already reported on
        # the status key), or the metrics port
        print(f"rollmap robot: {exc}", file=sys.stderr)
        return 2
    finally:
        outbox.close()
    return 0
