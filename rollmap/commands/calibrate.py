"""``rollmap calibrate``: identify motor friction (freewheel logs) and terrain signatures (ground logs).

``friction``: logs recorded with the wheels lifted, holding several speeds in both directions (at
least two wheel revolutions per hold, so the eccentricity averages out); fits asymmetric Coulomb
+ viscous friction per wheel and writes it into the profile's ``[friction.*]`` sections.

``terrain``: logs of straight runs on one known surface at several speeds; stores that surface's
signature (C_r, 3 dB cutoff, rich-feature statistics, this robot's torque-vs-speed line) in the
fleet-shared terrain library.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rollmap.argtypes import positive_float


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "calibrate",
        help="fit motor friction or a terrain signature from robot logs",
        description="Calibration from robot logs: motor friction from freewheel runs (Fig. 8), terrain "
        "signatures from runs on a known surface (Fig. 12, 14, Table 1).",
    )
    sub = p.add_subparsers(dest="what", metavar="WHAT", required=True)

    f = sub.add_parser("friction", help="fit Coulomb + viscous friction per wheel from freewheel logs",
                       description="Fit tau_f(w) = Fc+ [w>0] - Fc- [w<0] + B w per wheel (motor side) from logs "
                       "recorded with the wheels lifted, and write it into the profile.")
    f.add_argument("logs", nargs="+", type=Path, metavar="LOG", help="freewheel robot logs (CSV or .rmlog)")
    f.add_argument("--profile", type=Path, required=True, help="robot profile TOML to update")
    f.add_argument("--out", type=Path, default=None, help="write the updated profile here (default: in place)")
    f.add_argument("--json", action="store_true", help="print the fit as JSON instead of a table")
    f.set_defaults(func=run_friction)

    t = sub.add_parser("terrain", help="store a known surface's signature in the terrain library",
                       description="From logs of straight runs on one known surface at several speeds, compute its "
                       "signature and add (or replace) it in the terrain library file.")
    t.add_argument("logs", nargs="+", type=Path, metavar="LOG", help="robot logs on that surface (CSV or .rmlog)")
    t.add_argument("--label", required=True, help="terrain name to store the signature under")
    t.add_argument("--profile", type=Path, required=True, help="robot profile TOML (with identified friction)")
    t.add_argument("--library", type=Path, required=True, help="terrain library TOML (created if missing)")
    t.add_argument("--window-s", type=positive_float, default=5.0, help="steady window length [s] (default 5)")
    t.add_argument("--json", action="store_true", help="print the signature as JSON")
    t.set_defaults(func=run_terrain)


def _steady_windows(paths: list[Path], profile, desc: str, window_config=None) -> list:
    """Read each log and cut its steady windows with ``profile``, with a progress bar over the logs."""
    from tqdm import tqdm

    from services.estimator.logio import read_log
    from services.estimator.pipeline import WindowConfig, current_ref_limit_a, estimate_log

    windows = []
    for path in tqdm(paths, desc=desc, unit="log", file=sys.stderr, disable=None):
        log = read_log(path, sample_period_s=profile.timing.sample_period_s, max_current_a=current_ref_limit_a(profile))
        windows.extend(estimate_log(profile, log, window_config=window_config or WindowConfig()).windows)
    return windows


def run_friction(args: argparse.Namespace) -> int:
    import numpy as np

    from services.estimator.calibration import (
        fit_friction, freewheel_points, profile_text_with_friction, zero_friction_profile,
    )
    from services.estimator.logio import LogFormatError
    from services.estimator.pipeline import EstimatorInputError
    from services.estimator.profile import WHEELS, ProfileError, load_profile

    windows = []
    try:
        profile = load_profile(args.profile)
        windows = _steady_windows(args.logs, zero_friction_profile(profile), "calibrate friction")
        fits = {}
        for i, wheel in enumerate(WHEELS):
            speed, torque = freewheel_points(windows, i, gear_ratio=getattr(profile.motor, wheel).gear_ratio,
                                             wheel_radius_m=profile.body.wheel_radius_m)
            fits[wheel] = fit_friction(speed, torque)
    except (ProfileError, LogFormatError, EstimatorInputError, OSError) as exc:
        print(f"rollmap calibrate friction: {exc}")
        return 2
    except ValueError as exc:
        print(f"rollmap calibrate friction: {exc} ({len(windows)} steady freewheel windows found in {len(args.logs)} logs)")
        return 2
    out = args.out or args.profile
    text = profile_text_with_friction(args.profile.read_text(), fits)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(text)
    load_profile(tmp)  # never replace a good profile with one that does not load
    tmp.replace(out)
    report = {
        wheel: {
            **fit.as_profile_friction(),
            "speed_motor_radps": [round(float(v), 3) for v in fit.speed_radps],
            "torque_motor_nm": [float(v) for v in fit.torque_nm],
            "residual_pct": [round(float(v), 3) for v in fit.residual_pct],
            "residual_pct_max": float(np.max(np.abs(fit.residual_pct))),
        }
        for wheel, fit in fits.items()
    }
    if args.json:
        print(json.dumps({"profile": str(out), "wheels": report}, indent=2))
        return 0
    for wheel, fit in fits.items():
        print(f"{wheel}: Fc+ {fit.coulomb_pos_nm:.6g} N m, Fc- {fit.coulomb_neg_nm:.6g} N m, "
              f"B {fit.viscous_nms_per_rad:.6g} N m s/rad (motor side)")
        print("   motor speed [rad/s]   measured [N m]   fit residual [%]")
        for w, tau, r in zip(fit.speed_radps, fit.torque_nm, fit.residual_pct):
            print(f"   {w:18.2f}   {tau:14.6g}   {r:+16.3f}")
        print(f"   max |residual| {report[wheel]['residual_pct_max']:.3f} %")
    print(f"friction written to {out}")
    return 0


def run_terrain(args: argparse.Namespace) -> int:
    from services.estimator.calibration import classifier_window_config, terrain_signature
    from services.estimator.library import SCHEMA_VERSION, LibraryError, TerrainLibrary, load_library, save_library
    from services.estimator.classify import RICH_FEATURES, UNKNOWN
    from services.estimator.logio import LogFormatError
    from services.estimator.pipeline import EstimatorInputError
    from services.estimator.profile import ProfileError, load_profile

    if args.label == UNKNOWN or not args.label.strip():
        print(f"rollmap calibrate terrain: --label {args.label!r} is reserved or empty; name the surface")
        return 2
    try:
        profile = load_profile(args.profile)
        if args.library.exists():
            library = load_library(args.library)
        else:
            library = TerrainLibrary(schema_version=SCHEMA_VERSION, feature_names=list(RICH_FEATURES),
                                     description="terrain signatures calibrated with rollmap calibrate terrain")
        windows = _steady_windows(args.logs, profile, f"calibrate {args.label}",
                                  classifier_window_config(args.window_s))
        signature = terrain_signature(windows, profile_name=profile.name,
                                      rtob_bandwidth_radps=profile.observer.rtob_bandwidth_radps)
        library = library.with_terrain(args.label, signature)
    except (ProfileError, LibraryError, LogFormatError, EstimatorInputError, OSError, ValueError) as exc:
        print(f"rollmap calibrate terrain: {exc}")
        return 2
    save_library(args.library, library)
    if args.json:
        print(json.dumps({"library": str(args.library), "terrain": args.label, **signature.model_dump()}, indent=2))
        return 0
    line = signature.robots.get(profile.name)
    print(f"{args.label}: {signature.n_windows} windows at {signature.speeds_mps} m/s")
    print(f"   C_r {signature.cr_mean:.5f} +- {signature.cr_std:.5f}")
    print(f"   3 dB cutoff {signature.cutoff_hz_mean:.3f} +- {signature.cutoff_hz_std:.3f} Hz")
    if line is not None:
        print(f"   {profile.name}: mean rolling torque = {line.intercept_nm:.5f} + {line.slope_nm_per_mps:.5f} v N m "
              f"(R^2 {line.r_squared:.3f}, residual std {line.residual_std_nm:.2g} N m)")
    print(f"library {args.library}: {', '.join(library.terrains)}")
    return 0
