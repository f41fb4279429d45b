"""The paper experiments' building blocks on the twin: every run's own noise stream, percentages
against a zero truth, the plotted moving average, the spectrum figure's cutoff lines."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rollmap.commands.paper import _json_ready
from services.estimator import paper_experiments as pe
from services.estimator import paper_figures as pf
from services.estimator.profile import Friction, load_profile
from services.estimator.twin import load_terrains, simulate, straight_mission

PROFILE = load_profile()
CATALOGUE = load_terrains()


def _all_seeds(plan: pe.PaperPlan) -> dict:
    seeds = {("freewheel", "", 0.0): plan.run_seed("freewheel"),
             ("two_surfaces", "two_surfaces", 0.2): plan.run_seed("two_surfaces", "two_surfaces", 0.2)}
    for role, terrains in (("calibration", None), ("evaluation", None),
                           ("lookalike", (pe.LOOKALIKE_TERRAIN[0],))):
        seeds |= {(role, t, v): s for t, v, s in pe.straight_jobs(plan, role, terrains=terrains)}
    return seeds


def test_every_run_of_the_plan_has_its_own_seed_fixed_by_the_run_alone():
    plan = pe.PaperPlan()
    seeds = _all_seeds(plan)
    assert len(seeds) == 2 + 2 * 6 * 7 + 7
    assert len(set(seeds.values())) == len(seeds)  # no two runs share a stream
    assert _all_seeds(pe.PaperPlan()) == seeds  # the same plan, the same seeds
    # a run's seed is the run's own: the quick plan's 0.1 m/s tar road straight is the full plan's
    quick = pe.PaperPlan.quick()
    assert quick.run_seed("evaluation", "tar_road", 0.1) == seeds[("evaluation", "tar_road", 0.1)]
    # and the plan seeds still choose the streams
    other = pe.PaperPlan(evaluation_seed=203)
    assert other.run_seed("evaluation", "tar_road", 0.1) != seeds[("evaluation", "tar_road", 0.1)]
    assert other.run_seed("calibration", "tar_road", 0.1) == seeds[("calibration", "tar_road", 0.1)]


def _unit_texture_and_phase(terrain: str, speed_mps: float, seed: int) -> tuple[np.ndarray, float]:
    """The twin's unit-variance texture process under the left wheel, and its eccentricity phase."""
    _, truth = simulate(PROFILE, straight_mission(speed_mps, 0.6), world=terrain, seed=seed)
    k = CATALOGUE.index(terrain)
    rolling = PROFILE.body.wheel_radius_m * CATALOGUE.cr[k] * PROFILE.normal_load_n("left")
    unit = truth.texture_torque_nm[:, 0] / (CATALOGUE.texture_rms_frac[k] * rolling)
    amp = PROFILE.twin.eccentricity_torque_left_nm
    phase = math.asin(np.clip(truth.eccentricity_torque_nm[0, 0] / amp, -1.0, 1.0))  # wheel angle 0 at t = 0
    return unit, phase


def test_two_speeds_on_one_terrain_draw_independent_texture_and_phases():
    """The regression: with one seed per role every straight had the same white noise, so the
    texture realisations at 0.1 and 0.6 m/s were identical (correlation 1) with one phase pair."""
    plan = pe.PaperPlan()
    seed_slow = plan.run_seed("evaluation", "polished_cement", 0.1)
    slow, phase_slow = _unit_texture_and_phase("polished_cement", 0.1, seed_slow)
    seed_fast = plan.run_seed("evaluation", "polished_cement", 0.6)
    fast, phase_fast = _unit_texture_and_phase("polished_cement", 0.6, seed_fast)
    n = min(len(slow), len(fast))
    # 2000+ samples of a 4 Hz process at 2 kHz: ~10 independent corner periods, |r| of two
    # independent realisations stays well under 0.5; one shared stream gives exactly 1
    assert abs(np.corrcoef(slow[:n], fast[:n])[0, 1]) < 0.5
    assert phase_slow != pytest.approx(phase_fast, abs=1e-6)
    shared, phase_shared = _unit_texture_and_phase("polished_cement", 0.6, seed_slow)
    assert np.array_equal(shared[:n], slow[:n]) and phase_shared == phase_slow  # what one seed gave


def test_percentages_against_a_zero_truth_are_null_not_a_division_error():
    assert pe.percent_error(1.02, 1.0) == pytest.approx(2.0)
    assert pe.percent_error(-0.98, -1.0) == pytest.approx(2.0)  # % of |truth|
    assert math.isnan(pe.percent_error(1e-7, 0.0))
    assert np.isnan(pe.percent_of([0.1, 0.2], [0.0, 1.0])[0]) and pe.percent_of([0.1, 0.2], [0.0, 1.0])[1] == 20.0
    assert _json_ready({"error_pct": pe.percent_error(1e-7, 0.0)}) == {"error_pct": None}


def test_freewheel_fit_against_a_twin_without_viscous_friction():
    """``rollmap paper`` crashed with ZeroDivisionError here; now that term's % error is NaN
    (null in summary.json), its absolute error is reported and the other terms still are in %."""
    twin = PROFILE.twin.model_copy(update={"friction_left": Friction(coulomb_pos_nm=0.0021, coulomb_neg_nm=0.0019)})
    profile = PROFILE.model_copy(update={"twin": twin})
    plan = pe.PaperPlan(freewheel_speeds_mps=(0.2, 0.6))
    result = pe.run_freewheel(profile, plan)
    left = result.fit_error_pct["left"]
    assert math.isnan(left["viscous_nms_per_rad"])
    # the fit finds (close to) no viscous term: under 1e-6 N m s/rad, i.e. < 0.08 mN m at 76 rad/s
    assert abs(result.fit_error_abs["left"]["viscous_nms_per_rad"]) < 1e-6
    assert abs(left["coulomb_pos_nm"]) < 5.0 and abs(left["coulomb_neg_nm"]) < 5.0
    assert np.isfinite(result.compensated_residual_pct).all()


def test_moving_average_keeps_a_constant_up_to_both_ends():
    """Dividing by the kernel length pulled the ends to half (Fig. 11: 0.048 -> 0.022 N m)."""
    for n in (5, 200, 201):
        assert np.allclose(pe.moving_average(np.full(1000, 0.048), n), 0.048)
        assert np.allclose(pe.moving_average(np.full((1000, 2), [0.048, -0.03]), n), [0.048, -0.03])
    ramp = np.arange(100.0)
    smooth = pe.moving_average(ramp, 5)
    assert np.allclose(smooth[2:-2], ramp[2:-2])  # a centred mean keeps a line inside
    assert smooth[0] == pytest.approx(np.mean(ramp[:3]))  # at the end: the mean of what it covers


def test_spectrum_figure_draws_the_shown_spectrum_own_cutoff(tmp_path, monkeypatch):
    drawn = {}

    def keep(fig, path):
        drawn.update({line.get_label(): line.get_xdata()[0] for line in fig.axes[0].get_lines()[1:]})
        return path

    monkeypatch.setattr(pf, "_save", keep)
    freq = np.linspace(0.0, 50.0, 201)
    pf.fig_spectrum(tmp_path / "f.png", freq, 1.0 / (1.0 + (freq / 4.0) ** 2), 4.0, 4.47, 3.90, "t")
    assert drawn == {"twin corner 4.00 Hz": 4.0, "3 dB cutoff of this spectrum 4.47 Hz": 4.47,
                     "Table 1 estimate (all speeds) 3.90 Hz": 3.90}
    drawn.clear()
    pf.fig_spectrum(tmp_path / "f.png", freq, np.ones_like(freq), 4.0, math.nan, 3.90, "t")
    assert set(drawn) == {"twin corner 4.00 Hz", "Table 1 estimate (all speeds) 3.90 Hz"}
