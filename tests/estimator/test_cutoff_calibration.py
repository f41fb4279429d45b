"""The 3 dB cutoff a terrain calibration stores when some windows find no corner.

Two short gravel straights of the twin (corner 6 Hz) cut into 2.5 s windows, through the real
``rollmap estimate`` and ``rollmap calibrate terrain`` on CSV logs in ``tmp_path``: a 2.0 s window
whose fitted corner ran to the upper bound of its search was reported at 251.9 Hz, and the fleet
library stored gravel at 34.96 +- 82.02 Hz. A corner the band does not see is null, and the
calibration leaves it out and says so.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from rollmap.cli import main
from services.estimator.features import SpectrumConfig
from services.estimator.library import load_library
from services.estimator.logio import write_log
from services.estimator.profile import DEFAULT_PROFILE, load_profile
from services.estimator.twin import simulate, straight_mission

PROFILE = load_profile(DEFAULT_PROFILE)
GRAVEL_CORNER_HZ = 6.0  # services/estimator/twin/terrains.toml
FIT_MAX_HZ = SpectrumConfig().fit_max_hz


@pytest.fixture(scope="module")
def gravel_logs(tmp_path_factory) -> list[Path]:
    """`rollmap sim --straight 0.3 --distance 5 --world gravel --seed 5` and 0.5 m/s, seed 6."""
    folder = tmp_path_factory.mktemp("gravel")
    logs = []
    for speed, seed in ((0.3, 5), (0.5, 6)):
        log, _ = simulate(PROFILE, straight_mission(speed, distance_m=5.0), world="gravel", seed=seed)
        logs.append(write_log(folder / f"gravel_{speed}.csv", log))
    return logs


def test_no_window_reports_a_cutoff_above_the_fitted_band(gravel_logs, capsys):
    assert main(["estimate", str(gravel_logs[0]), "--window-s", "2.5", "--json"]) == 0
    windows = json.loads(capsys.readouterr().out)["windows"]
    cutoffs = [c for w in windows for c in (w["cutoff_hz"], w["left"]["cutoff_hz"], w["right"]["cutoff_hz"])]
    assert len(windows) == 6
    assert all(c is None or 0 < c <= FIT_MAX_HZ for c in cutoffs), cutoffs
    # the short last window (2.0 s) is the one whose corner ran to the bound: null, not 251.9 Hz
    assert windows[-1]["t_end_s"] - windows[-1]["t_start_s"] < 2.1 and windows[-1]["cutoff_hz"] is None
    found = [w["cutoff_hz"] for w in windows if w["cutoff_hz"] is not None]
    assert len(found) == 5 and all(abs(c - GRAVEL_CORNER_HZ) < 5.0 for c in found)


def test_calibration_leaves_windows_without_a_corner_out_and_says_so(gravel_logs, tmp_path, capsys):
    library = tmp_path / "fleet.toml"
    assert main(["calibrate", "terrain", "--label", "gravel", "--profile", str(DEFAULT_PROFILE),
                 "--library", str(library), "--window-s", "2.5", *map(str, gravel_logs)]) == 0
    err = capsys.readouterr().err
    assert "note: 1 of 9 windows found no 3 dB corner" in err
    gravel = load_library(library).terrains["gravel"]
    assert gravel.n_windows == 9
    # near the twin's corner, with the spread of 8 short windows' read-offs (it was 34.96 +- 82.02)
    assert math.isfinite(gravel.cutoff_hz_mean) and gravel.cutoff_hz_std < 3.0
    assert abs(gravel.cutoff_hz_mean - GRAVEL_CORNER_HZ) < gravel.cutoff_hz_std
