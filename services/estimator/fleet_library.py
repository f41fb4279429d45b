"""The terrain library the fleet's robots classify their mapping windows with.

Why a library of its own: a signature's spread depends on the window length it was computed on
(a 2.5 s window's C_r and spectral bands scatter more than a 5 s window's), and the mapping
windows are short so that few of them straddle a terrain boundary. The classifier allows for a
window shorter than the library's by scaling each terrain's covariance by the ratio of the window
lengths (``classify.observation_log_likelihoods``), so 2.5 s twin windows are classified correctly
against the 5 s library (``twin_default.toml``) too; but that scaling is an approximation (spread
in inverse proportion to the duration), while this library measures the spread at the robots' own
window length and at the speeds the generated missions drive. It is calibrated exactly like the
shipped one (``terrain_signature`` over steady windows of the twin on each terrain).

Regenerate the shipped file with ``python -m services.estimator.fleet_library``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.estimator.library import LIBRARY_DIR

FLEET_LIBRARY = LIBRARY_DIR / "twin_fleet.toml"
TERRAINS = ("polished_cement", "tar_road", "rubber_carpet", "gravel", "grass", "sand")
SPEEDS_MPS = (0.3, 0.4, 0.5, 0.6)
PLAN_SEED = 201
REPEATS = 2
"""Runs per terrain and speed, each with its own seed spawned from `PLAN_SEED` (`twin.seeds`)."""
STRAIGHT_M = 12.0


def build_fleet_library(window_s: float, *, profile_path: str | None = None):
    """Signatures of every twin terrain from 12 m straights at SPEEDS_MPS, windows of ``window_s``."""
    from services.estimator.calibration import classifier_window_config, terrain_signature
    from services.estimator.classify import RICH_FEATURES
    from services.estimator.library import SCHEMA_VERSION, TerrainLibrary
    from services.estimator.pipeline import estimate_log
    from services.estimator.profile import load_profile
    from services.estimator.twin import simulate, straight_mission
    from services.estimator.twin.seeds import run_seed

    profile = load_profile(profile_path)
    config = classifier_window_config(window_s)
    library = TerrainLibrary(
        schema_version=SCHEMA_VERSION, feature_names=list(RICH_FEATURES),
        description=f"fleet mapping signatures: {window_s:g} s windows, twin straights at {list(SPEEDS_MPS)} m/s "
        "(python -m services.estimator.fleet_library)",
    )
    for terrain in TERRAINS:
        windows = []
        for speed in SPEEDS_MPS:
            for repeat in range(REPEATS):
                log, _ = simulate(profile, straight_mission(speed, distance_m=STRAIGHT_M), world=terrain,
                                  seed=run_seed(PLAN_SEED, terrain, speed, repeat))
                windows += estimate_log(profile, log, window_config=config).windows
        signature = terrain_signature(windows, profile_name=profile.name,
                                      rtob_bandwidth_radps=profile.observer.rtob_bandwidth_radps)
        library = library.with_terrain(terrain, signature)
        print(f"{terrain}: {signature.n_windows} windows, C_r {signature.cr_mean:.5f} +- {signature.cr_std:.5f}")
    return library


def main(argv: list[str] | None = None) -> int:
    from services.estimator.library import save_library
    from services.estimator.service import MAPPING_WINDOW_S

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", nargs="?", default=str(FLEET_LIBRARY), help=f"library TOML (default {FLEET_LIBRARY})")
    parser.add_argument("--window-s", type=float, default=MAPPING_WINDOW_S)
    parser.add_argument("--profile", default=None)
    args = parser.parse_args(argv)
    save_library(Path(args.out), build_fleet_library(args.window_s, profile_path=args.profile))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
