"""Calibration fits (pure numpy): motor friction from freewheel runs, terrain signatures from ground runs.

Friction (the paper's Fig. 8 step): with the wheels lifted and the speed held constant, the
observer's disturbance torque is the motor friction ``f + B w`` of Fig. 2 (plus the wheel
eccentricity, which averages out over whole wheel revolutions). A least-squares fit of
``tau_f(w) = Fc+ [w > 0] - Fc- [w < 0] + B w`` over several speeds in both directions gives the
friction the RTOB then removes inside its loop (docs/physics.md, estimator step 3).

Terrain signature (Fig. 12, 14, Table 1): from steady straight windows on one known surface,
the C_r and cutoff statistics, the rich classifier's feature mean/covariance, and the robot's
mean rolling torque against speed with its line fit.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import nnls

from services.estimator.classify import feature_matrix
from services.estimator.library import TerrainSignature, TorqueLine
from services.estimator.profile import FrictionPair, RobotProfile
from services.estimator.windows import WindowConfig

CLASSIFIER_WINDOW_S = 5.0


@dataclass(frozen=True)
class FrictionFit:
    """Motor-side friction of one wheel and how well it explains each steady segment."""

    coulomb_pos_nm: float
    coulomb_neg_nm: float
    viscous_nms_per_rad: float
    speed_radps: np.ndarray  # motor speed of each steady segment
    torque_nm: np.ndarray  # measured mean motor-side torque of each segment

    def predict_nm(self, speed_radps: np.ndarray) -> np.ndarray:
        w = np.asarray(speed_radps, dtype=float)
        return self.coulomb_pos_nm * (w > 0) - self.coulomb_neg_nm * (w < 0) + self.viscous_nms_per_rad * w

    @property
    def residual_nm(self) -> np.ndarray:
        return self.torque_nm - self.predict_nm(self.speed_radps)

    @property
    def residual_pct(self) -> np.ndarray:
        """Residual of each segment in percent of its measured friction torque."""
        return 100.0 * self.residual_nm / np.maximum(np.abs(self.torque_nm), 1e-15)

    def as_profile_friction(self) -> dict[str, float]:
        return {
            "coulomb_pos_nm": float(self.coulomb_pos_nm),
            "coulomb_neg_nm": float(self.coulomb_neg_nm),
            "viscous_nms_per_rad": float(self.viscous_nms_per_rad),
        }


def fit_friction(speed_radps: np.ndarray, torque_nm: np.ndarray) -> FrictionFit:
    """Non-negative least squares for asymmetric Coulomb + viscous friction (Fig. 2's f + B w).

    ``speed_radps`` / ``torque_nm``: motor-side speed and torque at steady points (segment means).
    Needs both directions and at least two distinct speeds in one of them.
    """
    w = np.asarray(speed_radps, dtype=float).ravel()
    tau = np.asarray(torque_nm, dtype=float).ravel()
    if w.shape != tau.shape:
        raise ValueError(f"speed_radps has {w.size} values, torque_nm {tau.size}")
    pos, neg = w > 0, w < 0
    if not pos.any() or not neg.any():
        raise ValueError("friction fit needs steady runs in both directions (positive and negative speed)")
    if np.unique(np.round(np.abs(w), 6)).size < 2:
        raise ValueError("friction fit needs at least two different speeds to separate Coulomb from viscous")
    design = np.column_stack([pos.astype(float), -neg.astype(float), w])
    # Scale columns so NNLS is well conditioned (speeds are O(100) rad/s, indicators O(1)).
    scale = np.linalg.norm(design, axis=0)
    coef, _ = nnls(design / scale, tau)
    fc_pos, fc_neg, visc = coef / scale
    return FrictionFit(float(fc_pos), float(fc_neg), float(visc), w, tau)


def classifier_window_config(window_s: float | None = CLASSIFIER_WINDOW_S) -> WindowConfig:
    """Steady straight windows cut to ``window_s`` (the classifier's and the library's unit);
    ``None`` keeps each whole steady straight as one window (the paper's analysis, Table 1).

    The speed and yaw-rate tolerances are wider than the estimator's defaults: on rough ground
    (grass, sand on the twin) the texture torque shakes 50 ms block speeds by up to 0.011 m/s
    and the yaw rate by up to 0.054 rad/s while the robot holds a straight, and those are exactly
    the surfaces that must not go unclassified. Ramps (0.3 m/s^2 moves a block by 0.015 m/s)
    and turns stay out.
    """
    return WindowConfig(max_duration_s=window_s, min_duration_s=min(2.0, window_s or 2.0), speed_tolerance_mps=0.015,
                        speed_tolerance_frac=0.05, max_yaw_rate_radps=0.1)


def zero_friction_profile(profile: RobotProfile) -> RobotProfile:
    """The profile with no identified friction, so the RTOB output is the raw disturbance (Fig. 8, top)."""
    return profile.model_copy(update={"friction": FrictionPair()})


def freewheel_points(windows: Sequence, wheel: int, *, gear_ratio: float, wheel_radius_m: float):
    """Steady freewheel windows -> (motor speed rad/s, motor-side torque N m) of one wheel.

    ``windows`` come from the estimator run with ``zero_friction_profile``: each spans whole
    wheel revolutions (the eccentricity sinusoid averages out), so its mean torque is the friction
    ``f + B w`` at that speed, reflected to the wheel side; dividing by the gear ratio gives it
    back on the motor side where the profile keeps it.
    """
    stats = [w.left if wheel == 0 else w.right for w in windows]
    speed = np.array([gear_ratio * w.speed_mps / wheel_radius_m for w in windows])
    torque = np.array([s.mean_torque_nm / gear_ratio for s in stats])
    return speed, torque


@dataclass(frozen=True)
class LineFit:
    slope: float
    intercept: float
    r_squared: float
    residual_std: float


def fit_line(x: np.ndarray, y: np.ndarray) -> LineFit:
    """Ordinary least-squares line y = intercept + slope x (Fig. 12)."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.size < 2 or np.ptp(x) == 0:
        raise ValueError("a line fit needs at least two different x values")
    slope, intercept = np.polyfit(x, y, 1)
    resid = y - (intercept + slope * x)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(np.sum(resid**2)) / ss_tot if ss_tot > 0 else 1.0
    dof = max(x.size - 2, 1)
    return LineFit(float(slope), float(intercept), r2, float(np.sqrt(np.sum(resid**2) / dof)))


def window_mean_torque_nm(window) -> float:
    """Mean rolling torque of both wheels in one window, opposing the motion (Fig. 12, 14): signed
    by the direction of travel like C_r (eq. (6)), so that a window driven in reverse gives the
    same positive resistance as one driven forward."""
    direction = 1.0 if window.speed_mps >= 0 else -1.0
    return direction * 0.5 * (window.left.mean_torque_nm + window.right.mean_torque_nm)


def speed_groups(speeds_mps: np.ndarray, *, rel_tol: float = 0.1) -> np.ndarray:
    """Group window speeds (magnitudes, m/s: the signature does not depend on the direction) that
    belong to the same commanded speed; returns a group index per window, groups in increasing speed."""
    s = np.abs(np.asarray(speeds_mps, dtype=float))
    order = np.argsort(s)
    group = np.empty(s.size, dtype=int)
    g, ref = -1, -np.inf
    for i in order:
        if s[i] > ref * (1 + rel_tol) + 1e-9:
            g, ref = g + 1, s[i]
        group[i] = g
    return group


def terrain_signature(windows: Sequence, *, profile_name: str, rtob_bandwidth_radps: float) -> TerrainSignature:
    """Signature of one known surface from its steady straight windows at several speeds.

    Each statistic uses the windows where it exists: the paper's C_r/cutoff pair where the 3 dB
    read-off found a corner, the rich features (``n_windows`` counts these) where all are finite.
    """
    if len(windows) < 3:
        raise ValueError(f"terrain calibration needs at least 3 steady windows, got {len(windows)}")
    x = feature_matrix(windows, "rich")
    rich_ok = np.all(np.isfinite(x), axis=1)
    pair = np.array([[w.cr, w.cutoff_hz] for w in windows], dtype=float)
    pair = pair[np.all(np.isfinite(pair), axis=1)]
    if rich_ok.sum() < 3 or len(pair) < 3:
        raise ValueError(f"of {len(windows)} windows only {int(rich_ok.sum())} have finite rich features and "
                         f"{len(pair)} a finite C_r and cutoff; at least 3 of each are needed")
    x = x[rich_ok]
    cr, cutoff = pair[:, 0], pair[:, 1]
    windows = [w for w, ok in zip(windows, rich_ok) if ok]
    speed = np.array([abs(w.speed_mps) for w in windows])
    torque = np.array([window_mean_torque_nm(w) for w in windows])
    groups = speed_groups(speed)
    g_speed = np.array([speed[groups == g].mean() for g in range(groups.max() + 1)])
    g_torque = np.array([torque[groups == g].mean() for g in range(groups.max() + 1)])
    robots = {}
    if g_speed.size >= 2:
        line = fit_line(speed, torque)
        robots[profile_name] = TorqueLine(
            slope_nm_per_mps=line.slope,
            intercept_nm=line.intercept,
            r_squared=line.r_squared,
            residual_std_nm=line.residual_std,
            rtob_bandwidth_radps=rtob_bandwidth_radps,
            speeds_mps=[round(float(v), 4) for v in g_speed],
            mean_torque_nm=[float(t) for t in g_torque],
        )
    cov = np.atleast_2d(np.cov(x, rowvar=False))
    return TerrainSignature(
        cr_mean=float(cr.mean()),
        cr_std=float(cr.std(ddof=1)),
        cutoff_hz_mean=float(cutoff.mean()),
        cutoff_hz_std=float(cutoff.std(ddof=1)),
        n_windows=len(windows),
        window_s_mean=float(np.mean([w.t_end_s - w.t_start_s for w in windows])),
        speeds_mps=[round(float(v), 4) for v in g_speed],
        feature_mean=[float(v) for v in x.mean(axis=0)],
        feature_cov=[[float(v) for v in row] for row in cov],
        robots=robots,
    )


def profile_text_with_friction(text: str, fits: dict[str, FrictionFit]) -> str:
    """Rewrite the ``[friction.<wheel>]`` sections of a profile's TOML text, keeping everything else.

    Only the three friction keys of each fitted wheel change; comments, the ``[twin]`` section and
    key order survive, so the profile stays a reviewable file. A header is found however TOML lets it
    be spelled (``[ friction.left ]   # motor side``), and so is a quoted key, since a second header
    or key would make the profile invalid. A missing section is appended; a wheel whose friction is
    written another way (an inline table or dotted keys under ``[friction]``) raises ValueError
    rather than being guessed at.
    """
    lines = text.splitlines()
    for wheel, fit in fits.items():
        values = fit.as_profile_friction()
        header = re.compile(rf"""\s*\[\s*friction\s*\.\s*(?:{wheel}|"{wheel}"|'{wheel}')\s*\]\s*(?:#.*)?""")
        try:
            start = next(i for i, ln in enumerate(lines) if header.fullmatch(ln))
        except StopIteration:
            if wheel in tomllib.loads(text).get("friction", {}):
                raise ValueError(f"friction.{wheel} is not written as a [friction.{wheel}] section (an inline "
                                 "table or dotted keys); make it one for calibrate to rewrite it") from None
            lines += ["", f"[friction.{wheel}]", *(f"{k} = {v:.6g}" for k, v in values.items())]
            continue
        end = next((i for i in range(start + 1, len(lines)) if lines[i].lstrip().startswith("[")), len(lines))
        body = [ln for ln in lines[start + 1 : end] if ln.split("=")[0].strip().strip("\"'") not in values]
        while body and not body[-1].strip():
            body.pop()
        new = [*(f"{k} = {v:.6g}" for k, v in values.items()), *body]
        lines[start + 1 : end] = [*new, ""] if end < len(lines) else new
    return "\n".join(lines) + "\n"
