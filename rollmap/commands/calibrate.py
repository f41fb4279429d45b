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
import math
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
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
    """Read each log and cut its steady windows with ``profile``, with a progress bar over the logs.

    The log is read with the encoder-jump and current limits ``rollmap estimate`` uses, so a bad
    sample is refused by the reader, whose message names the file, not later by the estimator.
    """
    from tqdm import tqdm

    from services.estimator.logio import read_log
    from services.estimator.pipeline import WindowConfig, estimate_log, log_reader_limits

    windows = []
    for path in tqdm(paths, desc=desc, unit="log", file=sys.stderr, disable=None):
        log = read_log(path, **log_reader_limits(profile))
        windows.extend(estimate_log(profile, log, window_config=window_config or WindowConfig()).windows)
    return windows


def _error(command: str, message: str) -> int:
    """Report a refused calibration the way ``rollmap estimate`` does: one line on stderr, exit 2."""
    print(f"rollmap calibrate {command}: {message}", file=sys.stderr)
    return 2


def _write_problem(path: Path, exc: Exception) -> str:
    """One line on why ``path`` was not written: the OS's reason, or why its new content was refused."""
    if isinstance(exc, OSError):
        return f"cannot write {path}: {exc.strerror or exc}"
    return f"{path} not written: {exc}"


def _warn_short_holds(windows: list, wheel_radius_m: float) -> None:
    """Name every freewheel window shorter than one wheel revolution: the wheel's eccentricity (Fig. 11)
    does not average out of its mean torque, which biases the fit. It is still fitted (a hold the
    operator cannot repeat is better used than lost), but the README asks for two revolutions + 1.5 s."""
    for w in windows:
        revolutions = abs(w.speed_mps) * (w.t_end_s - w.t_start_s) / (2.0 * math.pi * wheel_radius_m)
        if revolutions < 1.0:
            print(f"rollmap calibrate friction: warning: the hold at {w.speed_mps:+.3f} m/s gives a steady window "
                  f"of {w.t_end_s - w.t_start_s:.2f} s (t = {w.t_start_s:.2f} s), {revolutions:.2f} wheel "
                  "revolutions: the eccentricity does not average out of it; hold each speed for at least two "
                  "revolutions plus 1.5 s", file=sys.stderr)


def run_friction(args: argparse.Namespace) -> int:
    import numpy as np

    from services.estimator.calibration import (
        fit_friction, freewheel_points, profile_text_with_friction, zero_friction_profile,
    )
    from services.textfile import replace_text_atomically
    from services.estimator.logio import LogFormatError
    from services.estimator.pipeline import EstimatorInputError
    from services.estimator.profile import WHEELS, ProfileError, load_profile

    windows = []
    try:
        profile = load_profile(args.profile)
        source = args.profile.read_text(encoding="utf-8")
        windows = _steady_windows(args.logs, zero_friction_profile(profile), "calibrate friction")
        _warn_short_holds(windows, profile.body.wheel_radius_m)
        fits = {}
        for i, wheel in enumerate(WHEELS):
            speed, torque = freewheel_points(windows, i, gear_ratio=getattr(profile.motor, wheel).gear_ratio,
                                             wheel_radius_m=profile.body.wheel_radius_m)
            fits[wheel] = fit_friction(speed, torque)
    except (ProfileError, LogFormatError, EstimatorInputError, OSError) as exc:
        return _error("friction", str(exc))
    except ValueError as exc:
        return _error("friction", f"{exc} ({len(windows)} steady freewheel windows found in {len(args.logs)} logs)")
    out = args.out or args.profile

    def loads(tmp: Path) -> None:
        """Never replace a good profile with one that does not load; the temporary file is gone by
        the time the message is read, so the message does not name it."""
        try:
            load_profile(tmp)
        except ProfileError as exc:
            raise ProfileError(f"the rewritten profile does not load: {str(exc).removeprefix(f'{tmp}: ')}") from exc

    try:
        replace_text_atomically(out, profile_text_with_friction(source, fits), check=loads)
    except (OSError, ValueError) as exc:  # ProfileError is a ValueError
        return _error("friction", _write_problem(out, exc))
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


def _library_to_extend(path: Path):
    """The library at ``path`` (a new, empty one if there is none) that ``calibrate terrain`` may add to.

    A library over other features than the classifier's (another rollmap version's) is refused
    here: a terrain appended to it would give a file ``rollmap estimate`` then refuses.
    """
    from services.estimator.classify import RICH_FEATURES
    from services.estimator.library import SCHEMA_VERSION, LibraryError, TerrainLibrary, load_library

    if not path.exists():
        return TerrainLibrary(schema_version=SCHEMA_VERSION, feature_names=list(RICH_FEATURES),
                              description="terrain signatures calibrated with rollmap calibrate terrain")
    library = load_library(path)
    if library.feature_names != list(RICH_FEATURES):
        raise LibraryError(f"{path}: feature_names {library.feature_names} are not the classifier's "
                           f"{list(RICH_FEATURES)}; calibrate into a new library file")
    return library


@contextmanager
def _locked_library(path: Path) -> Iterator[Path]:
    """``library_lock(path)``, with any OSError in it (taking the lock, saving) reported as the
    library's: a path that cannot be written is then one line naming it, like a bad library file."""
    from services.estimator.library import LibraryError, library_lock

    try:
        with library_lock(path) as target:
            yield target
    except OSError as exc:
        raise LibraryError(_write_problem(path, exc)) from exc


def run_terrain(args: argparse.Namespace) -> int:
    from services.estimator.calibration import classifier_window_config, terrain_signature
    from services.estimator.library import LibraryError, save_library, terrain_count_problem, terrain_name_problem
    from services.estimator.logio import LogFormatError
    from services.estimator.pipeline import EstimatorInputError
    from services.estimator.profile import ProfileError, load_profile

    if problem := terrain_name_problem(args.label):  # the library would refuse it, after every log was read
        return _error("terrain", f"--label {args.label!r} {problem}; name the surface")
    try:
        profile = load_profile(args.profile)
        with _locked_library(args.library) as target:  # where it cannot be written, fail now, not after the logs
            terrains = _library_to_extend(args.library).terrains
            if problem := terrain_count_problem(len(terrains.keys() | {args.label})):
                raise LibraryError(f"{args.library}: no room for --label {args.label!r}: {problem}")
            tempfile.TemporaryFile(dir=target.parent).close()
        windows = _steady_windows(args.logs, profile, f"calibrate {args.label}",
                                  classifier_window_config(args.window_s))
        signature = terrain_signature(windows, profile_name=profile.name,
                                      rtob_bandwidth_radps=profile.observer.rtob_bandwidth_radps)
        with _locked_library(args.library):
            library = _library_to_extend(args.library)  # again: another run may have saved meanwhile
            old = library.terrains.get(args.label)
            replaced = old is not None and profile.name in old.robots
            library = library.with_terrain(args.label, signature, profile_name=profile.name)
            save_library(args.library, library)
    except (ProfileError, LibraryError, LogFormatError, EstimatorInputError, OSError, ValueError) as exc:
        return _error("terrain", str(exc))
    if no_corner := sum(not math.isfinite(w.cutoff_hz) for w in windows):
        print(f"rollmap calibrate terrain: note: {no_corner} of {len(windows)} windows found no 3 dB corner in "
              "their spectrum band; the C_r and cutoff statistics leave them out", file=sys.stderr)
    line = signature.robots.get(profile.name)
    if line is None:
        print(f"rollmap calibrate terrain: warning: every window is at one speed ({signature.speeds_mps} m/s), so "
              f"no torque-vs-speed line was fitted for {profile.name!r}"
              + (" and the line stored before was removed" if replaced else "")
              + "; drive at least two speeds", file=sys.stderr)
    elif replaced:
        print(f"rollmap calibrate terrain: note: replaced the {args.label} torque line stored for profile "
              f"{profile.name!r}; a different robot needs its own profile name to keep both", file=sys.stderr)
    if args.json:
        print(json.dumps({"library": str(args.library), "terrain": args.label, **signature.model_dump()}, indent=2))
        return 0
    print(f"{args.label}: {signature.n_windows} windows at {signature.speeds_mps} m/s")
    print(f"   C_r {signature.cr_mean:.5f} +- {signature.cr_std:.5f}")
    print(f"   3 dB cutoff {signature.cutoff_hz_mean:.3f} +- {signature.cutoff_hz_std:.3f} Hz")
    if line is not None:
        print(f"   {profile.name}: mean rolling torque = {line.intercept_nm:.5f} + {line.slope_nm_per_mps:.5f} v N m "
              f"(R^2 {line.r_squared:.3f}, residual std {line.residual_std_nm:.2g} N m)")
    print(f"library {args.library}: {', '.join(library.terrains)}")
    return 0
