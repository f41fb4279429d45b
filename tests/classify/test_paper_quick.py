"""`rollmap paper --quick` end to end, as CI runs it: every figure is a real PNG and summary.json
meets the acceptance figures measured on the twin."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from services.estimator.paper_experiments import PaperPlan

FIGURES = (
    "fig08_freewheel", "fig09_position", "fig10_velocity", "fig11_rtob_cement", "fig12_line_fit",
    "fig13_two_surfaces", "fig14_means", "fig15_boxplots", "fig16_spectrum_polished_cement",
    "fig17_spectrum_tar_road",
)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def paper_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("paper")
    repo = Path(__file__).resolve().parents[2]
    proc = subprocess.run([sys.executable, "-m", "rollmap.cli", "paper", "--quick", "--out", str(out)],
                          cwd=repo, capture_output=True, text=True, timeout=800)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "rollmap paper" in proc.stderr  # the tqdm progress bar
    return out


def test_every_figure_is_a_valid_png(paper_dir):
    for name in FIGURES:
        path = paper_dir / f"{name}.png"
        assert path.read_bytes()[:8] == PNG_MAGIC, name
        with Image.open(path) as img:
            img.verify()
        with Image.open(path) as img:
            assert img.size[0] >= 400 and img.size[1] >= 250, name


def test_summary_meets_the_acceptance_figures(paper_dir):
    s = json.loads((paper_dir / "summary.json").read_text())
    assert sorted(s["figures"]) == sorted(f"{n}.png" for n in FIGURES)
    assert s["classification_accuracy"] >= 0.99
    assert s["classification"]["rich"]["windows"] >= 60
    assert set(s["classification"]["rich"]["per_terrain"]) == {
        "polished_cement", "tar_road", "rubber_carpet", "gravel", "grass", "sand"}
    assert s["unknown_detection_rate"] >= 0.9
    assert s["unknown_detection"]["rich"]["lookalike"] >= 0.9
    assert s["friction_fit"]["error_pct_max"] < 5.0
    assert s["freewheel_residual_pct_max"] < 5.0
    assert s["rtob_error_pct_max"] < 5.0
    for terrain, row in s["cutoff_hz"].items():
        assert set(row) >= {"configured", "estimated"}, terrain
        assert row["estimated"] > 0
    # C_r is what robots share: the twin's catalogue value comes back
    for terrain, row in s["cr"].items():
        assert abs(row["error_pct"]) < 5.0, terrain
    assert (paper_dir / "table1.md").read_text().count("|") > 20
    assert s["two_surfaces"]["accuracy_away_from_boundary"] >= 0.9


def test_every_run_draws_its_own_noise(paper_dir):
    """Every twin run of the plan has its own seed (one seed per role made every terrain and
    speed share one noise stream), and it is the plan's ``run_seed`` of that run."""
    seeds = json.loads((paper_dir / "summary.json").read_text())["run_seeds"]
    assert len(seeds) == 1 + 2 * 6 * 3 + 3 + 1 and len(set(seeds.values())) == len(seeds)
    plan = PaperPlan.quick()
    assert seeds.pop("freewheel") == plan.run_seed("freewheel")
    for key, seed in seeds.items():
        role, run = key.split(" ")
        terrain, speed = run.split("@")
        assert seed == plan.run_seed(role, terrain, float(speed)), key
