"""``rollmap sim``: run the digital twin and write the robot log plus the ground truth.

Writes ``DIR/log.csv`` (or ``DIR/log.rmlog``), ``DIR/truth.npz`` and ``DIR/run.json``
(what was run: profile, mission, world, seed, sample count). The three are written into a staging
directory inside DIR and renamed into place at the end, the log last, so an interrupted or failed
run never leaves a truncated log under its final name, nor a log beside another run's truth.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from rollmap.argtypes import finite_float, non_negative_int, nonzero_float, positive_float

RUN_FILES = ("log.csv", "log.rmlog", "truth.npz", "run.json")
"""What a run leaves in DIR: all of them go before a new run's files are renamed in."""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sim",
        help="simulate the robot (digital twin) and write its log and ground truth",
        description="Run the digital twin on a mission in a world of terrain regions; writes the robot log "
        "(what the microcontroller records) and, separately, the ground truth.",
    )
    p.add_argument("--profile", type=Path, default=None, help="robot profile TOML (default: the shipped paper_ddr)")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--mission", help="mission TOML file, or the name of a shipped mission (e.g. paper_straight)")
    what.add_argument("--straight", type=nonzero_float, metavar="SPEED_MPS",
                      help="a straight run at this cruise speed (negative: backwards)")
    what.add_argument("--square", type=positive_float, metavar="SIDE_M", help="a square with sides of this length")
    p.add_argument("--distance", type=positive_float, default=10.0, help="length of --straight [m] (default 10)")
    p.add_argument("--speed", type=nonzero_float, default=0.3, help="cruise speed of --square [m/s] (default 0.3)")
    p.add_argument("--accel", type=positive_float, default=0.3, help="acceleration of --straight/--square [m/s^2]")
    p.add_argument("--world", default=None,
                   help="world TOML file, or a terrain name for that terrain everywhere (default: the shipped yard)")
    p.add_argument("--terrains", type=Path, default=None, help="terrain catalogue TOML (default: the shipped one)")
    p.add_argument("--start", type=finite_float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("X_M", "Y_M", "YAW_RAD"),
                   help="start pose in the map frame")
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--freewheel", action="store_true",
                   help="wheels lifted, no ground contact (friction identification)")
    p.add_argument("--format", choices=("csv", "rmlog"), default="csv", help="robot log encoding")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rollmap.outdir import output_error, publish, staging_dir
    from services.estimator.logio import write_log
    from services.estimator.profile import DEFAULT_PROFILE, ProfileError, load_profile
    from services.estimator.twin import (
        Twin, TwinFileError, load_mission, load_terrains, square_mission, straight_mission,
    )

    try:
        profile = load_profile(args.profile)
        if args.mission is not None:
            mission = load_mission(args.mission)
        elif args.straight is not None:
            mission = straight_mission(args.straight, distance_m=args.distance, accel_mps2=args.accel)
        else:
            mission = square_mission(args.square, args.speed, accel_mps2=args.accel)
        terrains = load_terrains(args.terrains)
        twin = Twin(profile, mission, world=args.world, terrains=terrains, seed=args.seed,
                    start_pose=tuple(args.start), freewheel=args.freewheel)
        twin.check_step(twin.total_samples)
    except (ProfileError, TwinFileError, ValueError) as exc:
        print(f"rollmap sim: {exc}", file=sys.stderr)
        return 2

    try:
        staging = staging_dir(args.out)
    except OSError as exc:
        return output_error("sim", args.out, exc)
    try:
        log, truth = twin.step(twin.total_samples)
        log_name = write_log(staging / f"log.{args.format}", log, sample_period_s=profile.timing.sample_period_s).name
        truth_name = truth.save(staging / "truth.npz").name
        run_info = {
            "profile": str(args.profile or DEFAULT_PROFILE),
            "profile_name": profile.name,
            "mission": mission.source,
            "segments": [s.model_dump(exclude_unset=True) for s in mission.segments],
            "world": twin.world.source or f"uniform {twin.world.default_terrain}",
            "terrains": sorted(set(truth.terrain_left) | set(truth.terrain_right)),
            "start_pose": list(args.start),
            "seed": args.seed,
            "freewheel": args.freewheel,
            "sample_period_s": profile.timing.sample_period_s,
            "samples": len(log),
            "duration_s": len(log) * profile.timing.sample_period_s,
            "log": log_name,
            "truth": truth_name,
        }
        (staging / "run.json").write_text(json.dumps(run_info, indent=2) + "\n")
        publish(staging, args.out, [truth_name, "run.json", log_name], stale=RUN_FILES)
    except OSError as exc:
        return output_error("sim", args.out, exc)
    except ValueError as exc:  # the plant left the finite numbers (Twin.step)
        print(f"rollmap sim: {exc}", file=sys.stderr)
        return 2
    finally:
        shutil.rmtree(staging, ignore_errors=True)  # what an interrupted or failed run staged
    print(json.dumps({k: run_info[k] for k in ("samples", "duration_s", "terrains", "log", "truth")}))
    return 0
