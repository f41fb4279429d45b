"""``rollmap estimate LOG --profile P [--json]``: run the estimator over a recorded robot log.

Prints the steady straight windows with their features (mean rolling torque, C_r, 3 dB cutoff,
eccentricity) and the dead-reckoned path: a table for people, or with ``--json`` one JSON object
(``estimate_document``) for programs. A log or profile that cannot be used exits with status 2
and a message naming the file, line and column (or the profile field). With ``--library L`` every
window also carries ``terrain``: the classified ``label``, ``probabilities`` over the library's
terrains and ``unknown``, and the ``method`` (``services.estimator.classify``); a library the
classifier cannot use exits with status 2 too, before the log is estimated.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rollmap.argtypes import positive_float

PATH_RATE_HZ = 20.0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "estimate",
        help="estimate rolling torque, C_r, cutoff and path from a robot log",
        description="Run the DOB/RTOB estimator over a robot log (CSV or .rmlog) and print its "
        "steady straight windows with their features and the dead-reckoned path.",
    )
    p.add_argument("log", type=Path, help="robot log, CSV or binary .rmlog")
    p.add_argument("--profile", type=Path, default=None,
                   help="robot profile TOML (default: the shipped paper_ddr.toml)")
    p.add_argument("--json", action="store_true", help="write one JSON object instead of a table")
    p.add_argument("--window-s", type=positive_float, default=None,
                   help="cut straights into windows of at most this many seconds "
                   "(default: one window per straight, as in the paper's analysis)")
    p.add_argument("--library", type=Path, default=None,
                   help="terrain library TOML: classify every window (label and probabilities per terrain "
                   "and 'unknown'); windows are then the classifier's 5 s steady windows unless --window-s")
    p.add_argument("--method", choices=("rich", "paper"), default="rich",
                   help="classifier with --library: the rich spectral model or the paper's C_r + cutoff")
    p.add_argument("--path-rate-hz", type=positive_float, default=PATH_RATE_HZ,
                   help=f"rate of the path in the JSON output (default {PATH_RATE_HZ:g} Hz)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        profile, log = load_inputs(args.log, args.profile)
        classifier = None if args.library is None else load_classifier(args.library, args.method)
        result = estimate(profile, log, args.window_s, for_classifier=classifier is not None)
        document = estimate_document(result, path_rate_hz=args.path_rate_hz)
        for window, terrain in zip(document["windows"], classifier.classify(result.windows) if classifier else []):
            window["terrain"] = terrain.to_dict()
        text = json_text(document) if args.json else format_table(document)
    except ValueError as exc:
        print(f"rollmap estimate: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write(text)
    return 0


def json_text(document: dict) -> str:
    """``document`` as one line of JSON; a NaN or infinity in it (JSON has neither) is a ValueError
    saying so, reported like any bad input, instead of a traceback after part of the output."""
    try:
        return json.dumps(document, allow_nan=False) + "\n"
    except ValueError as exc:
        raise ValueError(f"--json: the result holds a number JSON cannot carry ({exc})") from exc


def load_classifier(path: str | Path, method: str, *, smooth: bool = True):
    """The classifier of ``method`` over the library at ``path``, built before any log is estimated; a
    library whose numbers the classifier cannot use (a std of 1e200) raises ``LibraryError`` naming the file.
    `rollmap robot` builds its classifier here too, and `rollmap up` checks its robots' library here,
    so that a library is refused with one message wherever it is given."""
    from services.estimator.classify import TerrainClassifier
    from services.estimator.library import LibraryError, load_library

    library = load_library(path)
    try:
        return TerrainClassifier(library, method=method, smooth=smooth)
    except ValueError as exc:
        raise LibraryError(f"{path}: {exc}") from exc


def load_inputs(log_path: Path, profile_path: Path | None):
    """The profile and the validated log; raises ``ProfileError``/``LogFormatError`` (ValueErrors)."""
    from services.estimator.logio import read_log
    from services.estimator.pipeline import log_reader_limits
    from services.estimator.profile import load_profile

    profile = load_profile(profile_path)
    log = read_log(log_path, **log_reader_limits(profile))
    return profile, log


def estimate(profile, log, window_s: float | None, *, for_classifier: bool = False):
    from services.estimator.calibration import CLASSIFIER_WINDOW_S, classifier_window_config
    from services.estimator.pipeline import estimate_log
    from services.estimator.windows import WindowConfig

    if for_classifier:  # the windows the terrain library was calibrated on
        config = classifier_window_config(window_s or CLASSIFIER_WINDOW_S)
    else:
        config = WindowConfig() if window_s is None else WindowConfig(max_duration_s=window_s)
    return estimate_log(profile, log, window_config=config)


def estimate_document(result, *, path_rate_hz: float) -> dict:
    """The JSON output: profile name, every window's features, the path decimated to ``path_rate_hz``."""
    path = result.path.decimated(path_rate_hz)
    return {
        "profile": result.profile_name,
        "windows": [w.to_dict() for w in result.windows],
        "path": {
            "time_s": path.time_s.tolist(),
            "x_m": path.x_m.tolist(),
            "y_m": path.y_m.tolist(),
            "yaw_rad": path.yaw_rad.tolist(),
            "speed_mps": path.speed_mps.tolist(),
            "distance_m": path.distance_m.tolist(),
        },
    }


def _number(value, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def format_table(document: dict) -> str:
    rows = [
        f"profile {document['profile']}: {len(document['windows'])} steady straight window(s)",
        f"{'t_start_s':>9} {'t_end_s':>8} {'speed_mps':>9} {'dist_m':>7} {'torque_L_nm':>11} {'torque_R_nm':>11} "
        f"{'C_r':>7} {'cutoff_hz':>9} {'ecc_L_nm':>8} {'ecc_R_nm':>8}"
        + ("  terrain (p)" if any("terrain" in w for w in document["windows"]) else ""),
    ]
    for w in document["windows"]:
        rows.append(
            f"{w['t_start_s']:9.2f} {w['t_end_s']:8.2f} {w['speed_mps']:9.3f} {w['distance_m']:7.2f} "
            f"{w['left']['mean_torque_nm']:11.5f} {w['right']['mean_torque_nm']:11.5f} {w['cr']:7.4f} "
            f"{_number(w['cutoff_hz'], '9.3f')} {_number(w['left']['eccentricity_nm'], '8.5f')} "
            f"{_number(w['right']['eccentricity_nm'], '8.5f')}"
            + (f"  {w['terrain']['label']} ({w['terrain']['probabilities'][w['terrain']['label']]:.3f})"
               if "terrain" in w else "")
        )
    path = document["path"]
    if path["time_s"]:
        rows.append(
            f"path: {len(path['time_s'])} points, end x={path['x_m'][-1]:.3f} m y={path['y_m'][-1]:.3f} m "
            f"yaw={path['yaw_rad'][-1]:.4f} rad, {path['distance_m'][-1]:.3f} m travelled"
        )
    return "\n".join(rows) + "\n"
