"""The paper's experiments on the digital twin, as functions that return numbers and arrays.

``rollmap paper`` is the shell around these (progress bar, worker processes, figures, files).
Everything is seeded: a plan and its seeds give the same numbers on every run, and every run
draws its own noise (``PaperPlan.run_seed``).

A percentage error against a true value of 0 (a twin without viscous friction, say) is NaN,
null in summary.json: no percentage of zero exists. The friction fit also reports its absolute
error per term, which is defined for every truth.

- Freewheel (Fig. 8): the wheels lifted, holds of at least two wheel revolutions at several
  speeds in both directions; ``calibration.fit_friction`` on the raw observer output, then the
  RTOB with the fitted friction, whose steady output should be zero.
- Straights (Fig. 9-12, 14-17, Table 1): 10 m straights at the paper's speeds on each terrain,
  once from the calibration seed (the terrain library) and once from the evaluation seed (the
  accuracy figures), cut into the classifier's 5 s steady windows.
- Two surfaces (Fig. 13): a straight from polished cement onto rubber carpet.
- Unknown surfaces: each terrain left out of the library in turn, plus a look-alike surface
  that has tar road's C_r but a rough, fast texture, so the mean torque alone cannot flag it and
  only the spectrum (the paper's cutoff, the rich model's bands) can.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.estimator.calibration import (
    classifier_window_config, fit_friction, fit_line, freewheel_points, terrain_signature, zero_friction_profile,
)
from services.estimator.classify import RICH_FEATURES, UNKNOWN, classify_windows
from services.estimator.features import harmonic_fit
from services.estimator.library import TerrainLibrary
from services.estimator.pipeline import estimate_log
from services.estimator.profile import WHEELS, Friction, RobotProfile
from services.estimator.twin import Mission, Segment, TerrainCatalogue, load_terrains, load_world, simulate
from services.estimator.twin import straight_mission
from services.estimator.twin.seeds import run_seed
from services.estimator.twin.world import WORLD_DIR

PAPER_SPEEDS_MPS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
PAPER_TERRAINS = ("polished_cement", "tar_road", "rubber_carpet", "gravel", "grass", "sand")
TABLE1_TERRAINS = ("tar_road", "polished_cement")
FRICTION_TERMS = tuple(Friction.model_fields)
# Not in any library: tar road's C_r with a gravel-like texture (rough, 6 Hz corner).
LOOKALIKE_TERRAIN = ("rolled_gravel", 0.020, 6.0, 0.25)


# What a twin run is for; its index is part of the run's seed (``PaperPlan.run_seed``).
RUN_ROLES = ("freewheel", "calibration", "evaluation", "lookalike", "two_surfaces")
SEED_RULE = ("each run's twin seed: numpy SeedSequence(plan seed, spawn_key=(role index in "
             f"{list(RUN_ROLES)}, crc32 of the terrain name, speed in mm/s)).generate_state(1)[0]; "
             "plan seed: calibration_seed for freewheel and calibration, evaluation_seed for the rest")


@dataclass(frozen=True)
class PaperPlan:
    speeds_mps: tuple[float, ...] = PAPER_SPEEDS_MPS
    terrains: tuple[str, ...] = PAPER_TERRAINS
    distance_m: float = 10.0
    calibration_seed: int = 101
    evaluation_seed: int = 202
    freewheel_speeds_mps: tuple[float, ...] = (0.05, 0.1, 0.2, 0.4, 0.6)
    two_surfaces_speed_mps: float = 0.2

    @classmethod
    def quick(cls) -> PaperPlan:
        """CI plan: three speeds (the 0.1 m/s of Fig. 10-11 among them), shorter straights."""
        return cls(speeds_mps=(0.1, 0.3, 0.6), distance_m=5.0, freewheel_speeds_mps=(0.1, 0.3, 0.6))

    def run_seed(self, role: str, terrain: str = "", speed_mps: float = 0.0) -> int:
        """The twin seed of one run (``SEED_RULE``): its own noise stream and eccentricity phases.

        Why: the twin draws its noise in sample order from its seed, so runs sharing a seed share
        one white-noise stream and one pair of phases; every terrain and speed would then carry the
        same texture realisation and the per-speed figures (Fig. 12's slope, the per-speed
        cutoffs) would move together. The seed depends only on the run itself (role, terrain,
        speed), not on ``--jobs``, the order the runs finish in, or which other runs the plan holds.
        """
        base = self.calibration_seed if role in ("freewheel", "calibration") else self.evaluation_seed
        return run_seed(base, terrain, speed_mps, RUN_ROLES.index(role))


def freewheel_calibration_mission(speeds_mps, wheel_radius_m: float, *, revolutions: float = 2.0,
                                  margin_s: float = 1.5) -> Mission:
    """Holds at ``+-speeds_mps`` (rim speed), each long enough for ``revolutions`` whole turns
    after the estimator trims its ends, so the eccentricity averages out of every hold."""
    segments = []
    for sign in (1.0, -1.0):
        for v in speeds_mps:
            rev_s = 2.0 * math.pi * wheel_radius_m / abs(v)
            segments.append(Segment(kind="hold", speed_mps=sign * v, accel_mps2=0.5,
                                    duration_s=max(4.0, revolutions * rev_s + margin_s)))
    return Mission(segments=tuple(segments), settle_s=0.5, source=f"freewheel holds at +-{list(speeds_mps)} m/s")


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average of ``n`` samples along axis 0 (for plotting noisy per-sample torques).

    Within ``n / 2`` samples of either end the kernel overhangs the data; each output is the mean
    of the samples the kernel covers there, so a constant stays that constant up to the ends
    (dividing by ``n`` instead would pull the ends toward zero, to half at the last sample)."""
    kernel = np.ones(n)
    x = np.asarray(x, dtype=float)
    covered = np.convolve(np.ones(x.shape[0]), kernel, mode="same")
    if x.ndim == 1:
        return np.convolve(x, kernel, mode="same") / covered
    return np.column_stack([np.convolve(x[:, i], kernel, mode="same") / covered for i in range(x.shape[1])])


def percent_of(part, whole):
    """``100 part / |whole|`` elementwise; NaN where ``whole`` is 0, whose percentage does not
    exist (summary.json writes it as null; see the module docstring)."""
    part, whole = np.asarray(part, dtype=float), np.asarray(whole, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(whole != 0.0, 100.0 * part / np.abs(whole), math.nan)
    return out if out.ndim else float(out)


def percent_error(estimate, truth):
    """Signed error of ``estimate`` in % of ``|truth|``; NaN where the truth is 0 (``percent_of``)."""
    return percent_of(np.asarray(estimate, dtype=float) - np.asarray(truth, dtype=float), truth)


def _decimate(n: int, max_points: int = 4000) -> np.ndarray:
    return np.arange(0, n, max(1, n // max_points))


# ----------------------------------------------------------------------------- freewheel


@dataclass
class FreewheelResult:
    fits: dict  # wheel -> FrictionFit
    truth: dict  # wheel -> Friction of the twin's plant
    fit_error_pct: dict  # wheel -> {term: error %, NaN for a true term of 0}
    fit_error_abs: dict  # wheel -> {term: fitted - true, in the term's unit}
    compensated_residual_pct: np.ndarray  # per steady window and wheel: |compensated| / |raw| in %, NaN if raw is 0
    series: dict  # decimated time series for Fig. 8

    @property
    def calibrated_friction(self) -> dict[str, Friction]:
        return {w: Friction(**fit.as_profile_friction()) for w, fit in self.fits.items()}


def run_freewheel(profile: RobotProfile, plan: PaperPlan) -> FreewheelResult:
    """Fig. 8, on the plan's freewheel seed."""
    mission = freewheel_calibration_mission(plan.freewheel_speeds_mps, profile.body.wheel_radius_m)
    log, _ = simulate(profile, mission, freewheel=True, seed=plan.run_seed("freewheel"))
    raw = estimate_log(zero_friction_profile(profile), log)
    fits = {}
    for i, wheel in enumerate(WHEELS):
        speed, torque = freewheel_points(raw.windows, i, gear_ratio=getattr(profile.motor, wheel).gear_ratio,
                                         wheel_radius_m=profile.body.wheel_radius_m)
        fits[wheel] = fit_friction(speed, torque)
    truth = {w: profile.plant_friction(w) for w in WHEELS}
    errors = {w: {term: percent_error(getattr(fits[w], term), getattr(truth[w], term)) for term in FRICTION_TERMS}
              for w in WHEELS}
    abs_errors = {w: {term: float(getattr(fits[w], term) - getattr(truth[w], term)) for term in FRICTION_TERMS}
                  for w in WHEELS}
    calibrated = with_friction(profile, {w: Friction(**f.as_profile_friction()) for w, f in fits.items()})
    comp = estimate_log(calibrated, log)
    # |compensated| in % of |raw| per hold and wheel: NaN for a hold whose raw mean is 0 (no friction)
    residual = np.abs(percent_of([[getattr(c, w).mean_torque_nm for w in WHEELS] for c in comp.windows],
                                 [[getattr(r, w).mean_torque_nm for w in WHEELS] for r in raw.windows]))
    idx = _decimate(len(log))
    smooth = round(0.1 / profile.timing.sample_period_s)
    series = {
        "time_s": log.time_s[idx],
        "raw_nm": moving_average(raw.signals.rtob_torque_nm, smooth)[idx],
        "compensated_nm": moving_average(comp.signals.rtob_torque_nm, smooth)[idx],
    }
    return FreewheelResult(fits, truth, errors, abs_errors, residual, series)


def with_friction(profile: RobotProfile, friction: dict[str, Friction]) -> RobotProfile:
    return profile.model_copy(update={"friction": profile.friction.model_copy(update=friction)})


# ----------------------------------------------------------------------------- straights


def catalogue_with_lookalike(base: TerrainCatalogue | None = None) -> TerrainCatalogue:
    base = base if base is not None else load_terrains()
    name, cr, corner, texture = LOOKALIKE_TERRAIN
    return TerrainCatalogue(
        names=(*base.names, name), cr=np.append(base.cr, cr), corner_hz=np.append(base.corner_hz, corner),
        texture_rms_frac=np.append(base.texture_rms_frac, texture),
    )


@dataclass
class StraightRun:
    """What one straight run leaves behind: its 5 s windows, and its whole steady straight as one
    window (the paper's analysis: RTOB mean at constant velocity, box plot, spectrum, cutoff)."""

    terrain: str
    speed_mps: float
    seed: int
    windows: list
    whole: object  # WindowFeatures of the whole steady straight
    true_mean_nm: np.ndarray  # (2,) the twin's ground torque over the same samples as ``whole``
    series: dict = field(default_factory=dict)  # Fig. 9-11, 13 time series when asked for

    @property
    def est_mean_nm(self) -> np.ndarray:
        return np.array([self.whole.left.mean_torque_nm, self.whole.right.mean_torque_nm])

    @property
    def rtob_error_pct(self) -> np.ndarray:
        return np.abs(percent_error(self.est_mean_nm, self.true_mean_nm))

    @property
    def box(self) -> dict:
        """Fig. 15 statistics of the left wheel (matplotlib ``bxp`` keys), at most 300 outliers."""
        s = self.whole.left
        step = max(1, len(s.outliers_nm) // 300)
        return {"q1": s.q1_nm, "med": s.median_nm, "q3": s.q3_nm, "whislo": s.whisker_low_nm,
                "whishi": s.whisker_high_nm, "fliers": list(s.outliers_nm[::step])}


def run_straight(profile: RobotProfile, terrain: str, speed_mps: float, seed: int, distance_m: float,
                 *, catalogue: TerrainCatalogue | None = None, world=None, keep_series: bool = False) -> StraightRun:
    """Simulate one straight and estimate it twice: 5 s windows (classifier) and the whole straight."""
    catalogue = catalogue if catalogue is not None else load_terrains()
    log, truth = simulate(profile, straight_mission(speed_mps, distance_m), world=world or terrain,
                          terrains=catalogue, seed=seed)
    result = estimate_log(profile, log, window_config=classifier_window_config())
    whole = estimate_log(profile, log, window_config=classifier_window_config(None)).windows
    if not result.windows or not whole:
        raise RuntimeError(f"no steady window in the {speed_mps} m/s straight on {terrain} (seed {seed})")
    whole = max(whole, key=lambda w: w.t_end_s - w.t_start_s)
    ts = profile.timing.sample_period_s
    start = int(round(whole.t_start_s / ts))
    stop = int(round(whole.t_end_s / ts)) + 1
    series = {}
    if keep_series:
        idx = _decimate(len(log))
        smooth = round(0.1 / ts)
        series = {
            "time_s": log.time_s[idx], "x_est_m": result.path.x_m[idx], "x_true_m": truth.x_m[idx],
            "v_est_mps": moving_average(result.path.speed_mps, round(0.05 / ts))[idx],
            "v_true_mps": truth.speed_mps[idx],
            "torque_smooth_nm": moving_average(result.signals.rolling_torque_nm, smooth)[idx],
            "terrain_left": truth.terrain_left[idx].tolist(),
        }
        # Fig. 11: the left wheel over the steady straight with its fitted eccentricity sinusoid
        est = result.signals.rolling_torque_nm[start:stop, 0]
        angle = log.encoder_counts[start:stop, 0] * profile.wheel_rad_per_count(WHEELS[0])
        _, cleaned = harmonic_fit(est, angle, 1)
        sidx = _decimate(stop - start)
        series["steady_time_s"] = log.time_s[start:stop][sidx]
        series["steady_torque_nm"] = moving_average(est, smooth)[sidx]
        series["steady_truth_nm"] = moving_average(truth.rolling_torque_nm[start:stop, 0], smooth)[sidx]
        series["steady_ecc_fit_nm"] = (est.mean() + est - cleaned)[sidx]
    return StraightRun(terrain, speed_mps, seed, result.windows, whole,
                       truth.rolling_torque_nm[start:stop].mean(axis=0), series)


def straight_jobs(plan: PaperPlan, role: str, terrains=None) -> list[tuple[str, float, int]]:
    """``(terrain, speed_mps, seed)`` of every straight of ``role``, each with its own seed."""
    return [(t, v, plan.run_seed(role, t, v)) for t in (terrains or plan.terrains) for v in plan.speeds_mps]


# ----------------------------------------------------------------------------- analysis


def build_library(profile: RobotProfile, runs: list[StraightRun], description: str) -> TerrainLibrary:
    library = TerrainLibrary(feature_names=list(RICH_FEATURES), description=description)
    for terrain in sorted({r.terrain for r in runs}):
        windows = [w for r in runs if r.terrain == terrain for w in r.windows]
        library = library.with_terrain(terrain, terrain_signature(
            windows, profile_name=profile.name, rtob_bandwidth_radps=profile.observer.rtob_bandwidth_radps))
    return library


def _rate(hits: int, total: int) -> float:
    return hits / total if total else math.nan


def classification_report(library: TerrainLibrary, runs: list[StraightRun]) -> dict:
    """Accuracy of both methods, per window (no smoothing) and along each run (Bayes filter)."""
    out = {}
    for method in ("rich", "paper"):
        for smooth in (False, True):
            hits: dict[tuple[str, float], list[int]] = {}
            for r in runs:
                labels = [c.label for c in classify_windows(r.windows, library, method=method, smooth=smooth)]
                got = hits.setdefault((r.terrain, r.speed_mps), [0, 0])
                got[0] += sum(label == r.terrain for label in labels)
                got[1] += len(labels)
            total = [sum(v[0] for v in hits.values()), sum(v[1] for v in hits.values())]
            out[f"{method}{'_smoothed' if smooth else ''}"] = {
                "accuracy": _rate(*total),
                "windows": total[1],
                "per_terrain": {t: _rate(sum(v[0] for k, v in hits.items() if k[0] == t),
                                         sum(v[1] for k, v in hits.items() if k[0] == t))
                                for t in sorted({k[0] for k in hits})},
                "per_speed": {f"{s:g}": _rate(sum(v[0] for k, v in hits.items() if k[1] == s),
                                              sum(v[1] for k, v in hits.items() if k[1] == s))
                              for s in sorted({k[1] for k in hits})},
            }
    return out


def unknown_report(library: TerrainLibrary, runs: list[StraightRun], lookalike_runs: list[StraightRun]) -> dict:
    """Fraction of windows called ``unknown``: each terrain left out in turn, and the look-alike."""
    out = {}
    for method in ("rich", "paper"):
        per_terrain = {}
        for terrain in sorted({r.terrain for r in runs}):
            partial = library.without(terrain)
            labels = [c.label for r in runs if r.terrain == terrain
                      for c in classify_windows(r.windows, partial, method=method, smooth=False)]
            per_terrain[terrain] = _rate(sum(label == UNKNOWN for label in labels), len(labels))
        look = [c.label for r in lookalike_runs
                for c in classify_windows(r.windows, library, method=method, smooth=False)]
        out[method] = {
            "left_out_min": min(per_terrain.values()),
            "left_out_mean": float(np.mean(list(per_terrain.values()))),
            "left_out_per_terrain": per_terrain,
            "lookalike": _rate(sum(label == UNKNOWN for label in look), len(look)),
            "lookalike_labels": {name: look.count(name) for name in sorted(set(look))},
        }
    return out


def estimated_cutoffs(runs: list[StraightRun]) -> dict[str, dict]:
    """Table 1: the estimator's 3 dB cutoff of each whole steady straight, averaged over the speeds
    weighted by the straight's steady duration (a spectrum's variance falls with its length; the
    paper: the cutoff does not change with the velocity), with the median and each speed's value."""
    out = {}
    for terrain in sorted({r.terrain for r in runs}):
        mine = sorted((r for r in runs if r.terrain == terrain), key=lambda r: r.speed_mps)
        cutoff = np.array([r.whole.cutoff_hz for r in mine])
        duration = np.array([r.whole.t_end_s - r.whole.t_start_s for r in mine])
        ok = np.isfinite(cutoff)
        weighted = float(np.sum(cutoff[ok] * duration[ok]) / np.sum(duration[ok])) if ok.any() else math.nan
        out[terrain] = {"estimated": weighted,
                        "median_over_speeds": _median_finite(cutoff),
                        "per_speed": {f"{r.speed_mps:g}": r.whole.cutoff_hz for r in mine},
                        "windows_median": _median_finite([w.cutoff_hz for r in mine for w in r.windows])}
    return out


def _finite(values) -> np.ndarray:
    """The finite numbers among ``values`` (an iterable of numbers or arrays), flattened: a
    cutoff that was not found or a percentage against a zero truth is NaN and drops out."""
    v = np.concatenate([np.ravel(np.asarray(x, dtype=float)) for x in values] or [np.empty(0)])
    return v[np.isfinite(v)]


def _median_finite(values) -> float:
    v = _finite(values)
    return float(np.median(v)) if v.size else math.nan


def _max_finite(values) -> float:
    v = _finite(values)
    return float(v.max()) if v.size else math.nan


def straight_job(job: tuple) -> StraightRun:
    """Picklable entry point for worker processes: ``(profile, terrain, speed, seed, distance, kwargs)``."""
    profile, terrain, speed, seed, distance, kwargs = job
    return run_straight(profile, terrain, speed, seed, distance, **kwargs)


def two_surfaces_world():
    """Fig. 13's world: polished cement, then rubber carpet from x = 5 m."""
    return load_world(WORLD_DIR / "two_surfaces.toml")


# ----------------------------------------------------------------------------- summary and figures


def _mean_torque_by_speed(runs: list[StraightRun], terrain: str) -> tuple[np.ndarray, np.ndarray]:
    mine = sorted((r for r in runs if r.terrain == terrain), key=lambda r: r.speed_mps)
    return np.array([r.speed_mps for r in mine]), np.array([float(np.mean(r.est_mean_nm)) for r in mine])


def paper_summary(plan: PaperPlan, freewheel: FreewheelResult, library: TerrainLibrary, runs: list[StraightRun],
                  lookalike: list[StraightRun], two: StraightRun) -> dict:
    """Every number ``rollmap paper`` reports, from the runs (JSON-ready except NaN)."""
    catalogue = load_terrains()
    cutoffs = estimated_cutoffs(runs)
    cutoff_hz = {}
    for terrain, est in cutoffs.items():
        configured = float(catalogue.corner_hz[catalogue.index(terrain)])
        cutoff_hz[terrain] = {"configured": configured, **est, "error_pct": percent_error(est["estimated"], configured)}
    cr = {}
    for terrain, sig in library.terrains.items():
        configured = float(catalogue.cr[catalogue.index(terrain)])
        eval_cr = [w.cr for r in runs if r.terrain == terrain for w in r.windows]
        cr[terrain] = {"configured": configured, "estimated": float(np.mean(eval_cr)),
                       "std": float(np.std(eval_cr)), "error_pct": percent_error(np.mean(eval_cr), configured)}
    classification = classification_report(library, runs)
    unknown = unknown_report(library, runs, lookalike)
    speeds, means = _mean_torque_by_speed(runs, "polished_cement")
    line = fit_line(speeds, means) if speeds.size >= 2 else None
    two_classes = classify_windows(two.windows, library, smooth=True)
    two_truth = [_terrain_under(two, w) for w in two.windows]
    return {
        "plan": {"speeds_mps": list(plan.speeds_mps), "terrains": list(plan.terrains), "distance_m": plan.distance_m,
                 "calibration_seed": plan.calibration_seed, "evaluation_seed": plan.evaluation_seed,
                 "seed_rule": SEED_RULE, "window_s": 5.0},
        "percent_of_zero": "a percentage error against a true value of 0 is null; maxima skip it",
        "rtob_error_pct_max": _max_finite(r.rtob_error_pct for r in runs),
        "rtob_error_pct": {f"{r.terrain}@{r.speed_mps:g}": _max_finite(r.rtob_error_pct) for r in runs},
        "freewheel_residual_pct_max": _max_finite([freewheel.compensated_residual_pct]),
        "friction_fit": {
            "fitted": {w: f.as_profile_friction() for w, f in freewheel.fits.items()},
            "twin_truth": {w: f.model_dump() for w, f in freewheel.truth.items()},
            "error_pct": freewheel.fit_error_pct,
            "error_abs": freewheel.fit_error_abs,
            "error_pct_max": _max_finite(abs(v) for errs in freewheel.fit_error_pct.values() for v in errs.values()),
            "fit_residual_pct_max": float(max(np.abs(f.residual_pct).max() for f in freewheel.fits.values())),
        },
        "cutoff_hz": cutoff_hz,
        "table1_error_pct_max": _max_finite(abs(cutoff_hz[t]["error_pct"]) for t in TABLE1_TERRAINS
                                            if t in cutoff_hz),
        "cr": cr,
        "line_fit_polished_cement": None if line is None else {
            "slope_nm_per_mps": line.slope, "intercept_nm": line.intercept, "r_squared": line.r_squared,
            "speeds_mps": speeds.tolist(), "mean_torque_nm": means.tolist()},
        "classification_accuracy": classification["rich"]["accuracy"],
        "classification": classification,
        "unknown_detection_rate": unknown["rich"]["left_out_min"],
        "unknown_detection": unknown,
        "two_surfaces": {
            "windows": len(two.windows),
            "true": two_truth,
            "classified": [c.label for c in two_classes],
            "accuracy_away_from_boundary": _rate(
                sum(t == c.label for t, c in zip(two_truth, two_classes) if t != "mixed"),
                sum(t != "mixed" for t in two_truth)),
        },
    }


def _terrain_under(run: StraightRun, window) -> str:
    """The terrain under both wheels for the whole window, or ``mixed`` if it straddles a boundary."""
    t = np.asarray(run.series["time_s"])
    names = np.asarray(run.series["terrain_left"], dtype=object)
    inside = names[(t >= window.t_start_s) & (t <= window.t_end_s)]
    return str(inside[0]) if inside.size and np.all(inside == inside[0]) else "mixed"


def table1_markdown(summary: dict) -> str:
    lines = ["| Surface | 3 dB cutoff, paper / twin (Hz) | 3 dB cutoff, estimated (Hz) | error (%) |",
             "|---|---|---|---|"]
    order = [*TABLE1_TERRAINS, *(t for t in summary["cutoff_hz"] if t not in TABLE1_TERRAINS)]
    for terrain in order:
        if terrain not in summary["cutoff_hz"]:
            continue
        row = summary["cutoff_hz"][terrain]
        lines.append(f"| {terrain} | {row['configured']:.2f} | {row['estimated']:.2f} | {row['error_pct']:+.1f} |")
    title = "Table 1: 3 dB cutoff per surface (whole steady straights, duration-weighted over the speeds)"
    return title + "\n\n" + "\n".join(lines) + "\n"


def write_figures(out_dir, freewheel: FreewheelResult, library: TerrainLibrary, runs: list[StraightRun],
                  two: StraightRun, summary: dict) -> list:
    from pathlib import Path

    from services.estimator import paper_figures as pf

    out = Path(out_dir)
    paths = []
    s = freewheel.series
    paths.append(pf.fig08_freewheel(out / "fig08_freewheel.png", s["time_s"], s["raw_nm"], s["compensated_nm"]))
    slow = next(r for r in runs if r.series)
    s = slow.series
    paths.append(pf.fig09_position(out / "fig09_position.png", s["time_s"], s["x_est_m"], s["x_true_m"]))
    paths.append(pf.fig10_velocity(out / "fig10_velocity.png", s["time_s"], s["v_est_mps"], s["v_true_mps"]))
    paths.append(pf.fig11_rtob_cement(out / "fig11_rtob_cement.png", s["steady_time_s"], s["steady_torque_nm"],
                                      s["steady_truth_nm"], s["steady_ecc_fit_nm"]))
    line = summary["line_fit_polished_cement"]
    paths.append(pf.fig12_line_fit(out / "fig12_line_fit.png", np.array(line["speeds_mps"]),
                                   np.array(line["mean_torque_nm"]), line["slope_nm_per_mps"], line["intercept_nm"],
                                   "polished cement"))
    s = two.series
    mids = np.array([0.5 * (w.start_pose[0] + w.end_pose[0]) for w in two.windows])
    paths.append(pf.fig13_two_surfaces(out / "fig13_two_surfaces.png", s["x_true_m"], s["torque_smooth_nm"],
                                       s["terrain_left"], mids, summary["two_surfaces"]["classified"]))
    terrains = sorted({r.terrain for r in runs}, key=lambda t: library.terrains[t].cr_mean)
    paths.append(pf.fig14_means(out / "fig14_means.png", {t: _mean_torque_by_speed(runs, t) for t in terrains}))
    mid_speed = sorted({r.speed_mps for r in runs})[len({r.speed_mps for r in runs}) // 2]
    boxes = {t: next(r.box for r in runs if r.terrain == t and r.speed_mps == mid_speed) for t in terrains}
    paths.append(pf.fig15_boxplots(out / "fig15_boxplots.png", boxes))
    for number, terrain in ((16, "polished_cement"), (17, "tar_road")):
        r = next(r for r in runs if r.terrain == terrain and r.speed_mps == mid_speed)
        row = summary["cutoff_hz"][terrain]
        paths.append(pf.fig_spectrum(out / f"fig{number}_spectrum_{terrain}.png", r.whole.spectrum_freq_hz,
                                     r.whole.spectrum_psd,
                                     row["configured"], r.whole.cutoff_hz, row["estimated"],
                                     f"Fig. {number}: spectrum of the RTOB output on {terrain.replace('_', ' ')}, "
                                     f"{mid_speed:g} m/s"))
    return paths
