"""Features of one steady window of rolling torque: what the paper reads off a straight.

- Box plot per wheel (Fig. 15): mean, std, quartiles, Tukey whiskers (the furthest samples within
  1.5 IQR of the box) and the outliers beyond them.
- ``C_r = tau_roll / (R N_w)`` (eq. (6)), per wheel and for both wheels together, signed so that
  rolling resistance is positive in either driving direction.
- Eccentricity: the amplitude of the torque component at the wheel rotation frequency (Fig. 11,
  Section VIII), by least squares on ``cos/sin`` of the wheel's own angle, so a speed that wobbles
  does not smear it.
  Over less than one revolution the harmonics of the rotation are not resolved from each other
  (they are one cycle per revolution apart: the Rayleigh limit), and fitted together they trade
  amplitude with the mean and trend (at 0.05 m/s a 5 s window is half a revolution, and three
  harmonics gave eccentricities 30-460 times the true one), so there only the first is fitted.
- Spectrum (Fig. 16-17, Table 1): Welch PSD of the rolling torque after removing the fitted
  eccentricity line and its first harmonics; a first-order (Lorentzian) texture spectrum seen
  through the observer's known response, ``S0 |H(f)|^2 / (1 + (f/fc)^2) + floor``, is fitted to
  it by the Whittle (chi-squared) likelihood of the log-spectrum, in log parameters, and the 3 dB
  cutoff is where the terrain part ``S0 / (1 + (f/fc)^2) + floor`` falls to half its
  zero-frequency value (none when the fitted corner ends at a bound of its search or the read-off
  lies above the fitted band: neither is measured). ``|H|^2`` is the product of first-order
  low-passes at the observer bandwidths (``observer_gain2``), so the cutoff is a property of the
  ground, not of the robot.
  The two wheels' PSDs are pooled for the window's cutoff (independent textures, same terrain).
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

import numpy as np
from numba import njit
from scipy import signal

TUKEY_WHISKER_IQR = 1.5
# How close (in log Hz) a fitted corner may come to either end of its search (e^3 either side of
# the band) and still count as found. The fit lands on a bound it is pushed against, or stalls
# short of it where the likelihood flattens towards it: by up to 1e-6 in the twin's windows, by
# 0.085 on a noiseless 1/f^2 roll-off over a floor. Corners found inside the search lay 0.26 or
# more from either bound in 2895 twin fits (2.5 s, 5 s and whole windows, every terrain).
_FC_BOUND_TOL = 0.1


@dataclass(frozen=True)
class SpectrumConfig:
    """Welch segment length and the frequency band the texture model is fitted over.

    8 s segments resolve the lowest corners (tar road 0.7 Hz) without leakage bias; above about
    12 Hz the encoder quantisation noise, which rises with frequency, is no longer a flat floor.
    The spectrum is computed from block means of the torque at about ``4 * keep_max_hz`` (the
    averaging's known response is divided out with the observer's), which costs a tenth of the
    full-rate computation at 2 kHz and changes nothing below ``keep_max_hz``.
    """

    segment_s: float = 8.0
    fit_max_hz: float = 12.0
    harmonics: int = 3
    keep_max_hz: float = 50.0

    def __post_init__(self) -> None:
        if not (self.segment_s > 0 and self.fit_max_hz > 0 and self.keep_max_hz > 0 and self.harmonics >= 0):
            raise ValueError("SpectrumConfig needs positive segment_s, fit_max_hz, keep_max_hz and harmonics >= 0: "
                             f"{self}")


@dataclass(frozen=True)
class WheelWindowStats:
    """One wheel's rolling torque (wheel side, N m) over one window."""

    mean_torque_nm: float
    std_torque_nm: float
    q1_nm: float
    median_nm: float
    q3_nm: float
    whisker_low_nm: float
    whisker_high_nm: float
    outliers_nm: tuple[float, ...]
    cr: float
    cutoff_hz: float
    eccentricity_nm: float


@dataclass(frozen=True)
class WindowFeatures:
    """One steady straight window: times (s), mean speed (m/s), path length (m), poses
    (x_m, y_m, yaw_rad) in the odom frame, per-wheel statistics, C_r and cutoff of both wheels,
    and the pooled Welch PSD (N^2 m^2 / Hz) with its frequencies (Hz) up to ``keep_max_hz``,
    eccentricity lines removed and the observer's known response divided out (the ground's
    torque spectrum, comparable between robots)."""

    t_start_s: float
    t_end_s: float
    speed_mps: float
    distance_m: float
    start_pose: tuple[float, float, float]
    end_pose: tuple[float, float, float]
    left: WheelWindowStats
    right: WheelWindowStats
    cr: float
    cutoff_hz: float
    spectrum_freq_hz: np.ndarray
    spectrum_psd: np.ndarray

    def to_dict(self) -> dict:
        """JSON-ready: arrays as lists, NaN (no estimate) as None."""
        out = asdict(self)
        out["spectrum_freq_hz"] = self.spectrum_freq_hz.tolist()
        out["spectrum_psd"] = self.spectrum_psd.tolist()
        return _nan_to_none(out)


def _nan_to_none(value):
    if isinstance(value, dict):
        return {k: _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_nan_to_none(v) for v in value]
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def box_plot(torque_nm: np.ndarray) -> tuple[float, float, float, float, float, tuple[float, ...]]:
    """Fig. 15's box: (q1, median, q3, whisker_low, whisker_high, outliers) with Tukey whiskers.

    Quartiles interpolate linearly between order statistics (numpy's default percentile method);
    the (up to) six order statistics involved come from ``_order_statistics``.
    """
    n = len(torque_nm)
    positions = [(n - 1) * q for q in (0.25, 0.5, 0.75)]
    ranks = sorted({min(n - 1, math.floor(p) + d) for p in positions for d in (0, 1)})
    value = _order_statistics(torque_nm, ranks)

    def interpolated(p: float) -> float:
        lo = math.floor(p)
        return float(value[lo] + (p - lo) * (value[min(n - 1, lo + 1)] - value[lo]))

    q1, median, q3 = (interpolated(p) for p in positions)
    reach = TUKEY_WHISKER_IQR * (q3 - q1)
    low, high, outliers = _whiskers(torque_nm, q1 - reach, q3 + reach)
    return q1, median, q3, low, high, tuple(outliers.tolist())


def _order_statistics(values: np.ndarray, ranks: list[int]) -> dict[int, float]:
    """The order statistics of ``values`` at the sorted, distinct ``ranks``.

    One working copy, partitioned in place one rank at a time: the middle rank first, then each
    side within its own part. numpy's single-rank partition is about ten times faster than its
    multi-rank one, and the parts shrink, so this costs about three passes over the data.
    """
    work = np.array(values, dtype=np.float64)
    out: dict[int, float] = {}
    todo = [(0, len(work), ranks)]
    while todo:
        lo, hi, part_ranks = todo.pop()
        if not part_ranks:
            continue
        m = len(part_ranks) // 2
        k = part_ranks[m]
        work[lo:hi].partition(k - lo)
        out[k] = float(work[k])
        todo.append((lo, k, part_ranks[:m]))
        todo.append((k + 1, hi, part_ranks[m + 1:]))
    return out


@njit(cache=True)
def _whiskers(torque_nm, fence_low, fence_high):
    """(lowest and highest sample inside the fences, the samples outside them in order), one pass."""
    low, high = math.inf, -math.inf
    outside = np.empty(torque_nm.shape[0])
    n_out = 0
    for v in torque_nm:
        if fence_low <= v <= fence_high:
            low = min(low, v)
            high = max(high, v)
        else:
            outside[n_out] = v
            n_out += 1
    return low, high, outside[:n_out]


@njit(cache=True)
def _harmonic_design(wheel_angle_rad, n_columns):
    """The design [1, trend, cos k theta, sin k theta for k = 1..] as an (n, n_columns) array."""
    n = wheel_angle_rad.shape[0]
    design = np.empty((n, n_columns))
    theta0 = wheel_angle_rad[0]
    for i in range(n):
        design[i, 0] = 1.0
        design[i, 1] = -1.0 + 2.0 * i / (n - 1) if n > 1 else 0.0
        c1 = math.cos(wheel_angle_rad[i] - theta0)
        s1 = math.sin(wheel_angle_rad[i] - theta0)
        c, s = c1, s1
        for col in range(2, n_columns, 2):
            design[i, col] = c
            design[i, col + 1] = s
            c, s = c * c1 - s * s1, s * c1 + c * s1
    return design


@njit(cache=True)
def _block_means(torque_nm, wheel_angle_rad, q):
    """Means over consecutive blocks of ``q`` samples of both wheels' torque and angle (rows of
    (2, n) arrays), (2, n // q) each, in one pass: four independent sums keep the adder busy.
    The last ``n % q`` samples are left out."""
    n_blocks = torque_nm.shape[1] // q
    torque_blocks = np.empty((2, n_blocks))
    angle_blocks = np.empty((2, n_blocks))
    for b in range(n_blocks):
        t0 = t1 = a0 = a1 = 0.0
        for j in range(b * q, (b + 1) * q):
            t0 += torque_nm[0, j]
            t1 += torque_nm[1, j]
            a0 += wheel_angle_rad[0, j]
            a1 += wheel_angle_rad[1, j]
        torque_blocks[0, b] = t0 / q
        torque_blocks[1, b] = t1 / q
        angle_blocks[0, b] = a0 / q
        angle_blocks[1, b] = a1 / q
    return torque_blocks, angle_blocks


def harmonic_fit(torque_nm: np.ndarray, wheel_angle_rad: np.ndarray, harmonics: int) -> tuple[float, np.ndarray]:
    """Least-squares fit of a mean, a trend and ``harmonics`` multiples of the wheel angle.

    Returns the amplitude (N m) of the first harmonic (the eccentricity line) and the torque with
    the fitted harmonics removed (mean and trend kept). Solved by the normal equations: the design
    has at most 2 + 2 * harmonics well-conditioned columns.
    """
    torque_nm = np.ascontiguousarray(torque_nm, dtype=np.float64)
    design = _harmonic_design(np.ascontiguousarray(wheel_angle_rad, dtype=np.float64), 2 + 2 * max(1, harmonics))
    coef = np.linalg.lstsq(design.T @ design, torque_nm @ design, rcond=None)[0]
    amplitude = float(math.hypot(coef[2], coef[3]))
    if harmonics == 0:
        return amplitude, torque_nm.copy()
    return amplitude, torque_nm - design[:, 2:] @ coef[2:]


@functools.lru_cache(maxsize=16)
def _hann(n: int) -> np.ndarray:
    """Periodic Hann window of ``n`` samples (Welch's), kept: windows of a robot share lengths."""
    window = signal.get_window("hann", n)
    window.flags.writeable = False
    return window


def welch_psd(torque_nm: np.ndarray, sample_period_s: float, segment_s: float) -> tuple[np.ndarray, np.ndarray]:
    """One-sided Welch PSD (N^2 m^2/Hz) of per-segment linearly detrended torque, Hann segments of
    ``segment_s`` (at most the whole record), 50 % overlap; the same estimate as
    ``scipy.signal.welch(..., window="hann", detrend="linear")``, vectorised over segments."""
    nperseg = min(len(torque_nm), max(8, round(segment_s / sample_period_s)))
    step = nperseg - nperseg // 2
    n_seg = 1 + (len(torque_nm) - nperseg) // step
    segments = np.lib.stride_tricks.as_strided(
        torque_nm, shape=(n_seg, nperseg), strides=(step * torque_nm.strides[0], torque_nm.strides[0])
    )
    ramp = np.arange(nperseg, dtype=float) - 0.5 * (nperseg - 1)
    ramp /= np.sqrt(np.sum(ramp**2))
    means = segments.mean(axis=1)
    slopes = segments @ ramp
    window = _hann(nperseg)
    spectra = np.fft.rfft((segments - means[:, None] - slopes[:, None] * ramp[None, :]) * window, axis=1)
    psd = np.mean(np.abs(spectra) ** 2, axis=0) * (2.0 * sample_period_s / np.sum(window**2))
    psd[0] /= 2.0
    if nperseg % 2 == 0:
        psd[-1] /= 2.0
    return np.fft.rfftfreq(nperseg, sample_period_s), psd


def observer_gain2(freq_hz: np.ndarray, bandwidths_radps: tuple[float, ...],
                   block_samples: int = 1, sample_period_s: float = 1.0) -> np.ndarray:
    """``|H(f)|^2`` of first-order low-passes in series at ``bandwidths_radps``, then of block
    means over ``block_samples`` samples of ``sample_period_s``."""
    freq_hz = np.asarray(freq_hz, dtype=float)
    gain2 = np.ones_like(freq_hz)
    for g in bandwidths_radps:
        gain2 = gain2 / (1.0 + (2.0 * np.pi * freq_hz / g) ** 2)
    if block_samples > 1:
        x = np.pi * freq_hz * sample_period_s
        with np.errstate(invalid="ignore", divide="ignore"):
            block = np.where(x == 0.0, 1.0, np.sin(block_samples * x) / (block_samples * np.sin(x)))
        gain2 = gain2 * block**2
    return gain2


@njit(cache=True)
def _whittle_terms(params, freq_hz, psd, gain2):
    """Whittle negative log-likelihood of ``S0 gain2/(1+(f/fc)^2) + floor`` in log parameters
    ``(log S0, log fc, log floor)``, its gradient, its Hessian and the Fisher information.

    With ``m`` the model and ``p`` the periodogram per bin, the cost is ``sum(log m + p/m)``;
    ``d cost/dm = (m - p)/m^2`` and ``d^2 cost/dm^2 = (2p - m)/m^3``, whose expectation
    (``p ~ m``) gives the Fisher information ``sum(dm_k dm_l / m^2)``, positive definite always.
    """
    s0 = math.exp(params[0])
    fc = math.exp(params[1])
    floor = math.exp(params[2])
    cost = 0.0
    grad = np.zeros(3)
    hess = np.zeros((3, 3))
    fisher = np.zeros((3, 3))
    dm = np.zeros(3)
    for i in range(freq_hz.shape[0]):
        x2 = (freq_hz[i] / fc) ** 2
        shape = gain2[i] / (1.0 + x2)
        model = s0 * shape + floor
        cost += math.log(model) + psd[i] / model
        d1 = (model - psd[i]) / model**2
        d2 = (2.0 * psd[i] - model) / model**3
        dm[0] = s0 * shape
        dm[1] = s0 * 2.0 * x2 * shape / (1.0 + x2)
        dm[2] = floor
        for k in range(3):
            grad[k] += d1 * dm[k]
            for j in range(3):
                hess[k, j] += d2 * dm[k] * dm[j]
                fisher[k, j] += dm[k] * dm[j] / model**2
        # second derivatives of the model: d2m/da2 = dm/da, d2m/dadb = dm/db, d2m/dc2 = dm/dc,
        # d2m/db2 = 4 S0 x2 (x2 - 1) shape / (1 + x2)^2
        hess[0, 0] += d1 * dm[0]
        hess[0, 1] += d1 * dm[1]
        hess[1, 0] += d1 * dm[1]
        hess[1, 1] += d1 * s0 * 4.0 * x2 * (x2 - 1.0) * shape / (1.0 + x2) ** 2
        hess[2, 2] += d1 * dm[2]
    return cost, grad, hess, fisher


@njit(cache=True)
def _whittle_fit(start, lower, upper, freq_hz, psd, gain2):
    """Maximum Whittle likelihood in log parameters within box bounds: projected Newton steps
    (the Fisher information where the Hessian is not positive definite), halved until the cost
    falls, over the variables that their gradient does not hold at a bound.

    A Newton method: it needs a start in the optimum's basin, which ``_grid_start`` gives (from a
    far start it can settle on the plateau where ``S0`` vanishes). Compiled, it replaces a general
    bounded quasi-Newton optimiser that cost half the window features' time, and it converges
    further: to a step below 1e-9 in log parameters.
    """
    x = np.minimum(np.maximum(start, lower), upper)
    cost, grad, hess, fisher = _whittle_terms(x, freq_hz, psd, gain2)
    for _ in range(200):
        free = np.ones(3, dtype=np.bool_)
        for k in range(3):
            if (x[k] <= lower[k] and grad[k] > 0.0) or (x[k] >= upper[k] and grad[k] < 0.0):
                free[k] = False
        idx = np.nonzero(free)[0]
        if idx.shape[0] == 0:
            break
        g = grad[idx]
        h = hess[idx][:, idx]
        if np.any(np.linalg.eigvalsh(h) <= 0.0):
            h = fisher[idx][:, idx]
        step = np.zeros(3)
        step[idx] = -np.linalg.solve(h, g)
        improved = False
        scale = 1.0
        for _ in range(30):
            trial = np.minimum(np.maximum(x + scale * step, lower), upper)
            trial_cost, trial_grad, trial_hess, trial_fisher = _whittle_terms(trial, freq_hz, psd, gain2)
            if trial_cost <= cost:
                improved = True
                break
            scale *= 0.5
        if not improved:
            break
        moved = np.max(np.abs(trial - x))
        x, cost, grad, hess, fisher = trial, trial_cost, trial_grad, trial_hess, trial_fisher
        if moved < 1e-9:
            break
    return x


@njit(cache=True)
def _grid_start(freq_hz, psd, gain2, n_grid):
    """Start of the likelihood fit: over ``n_grid`` log-spaced ``fc`` across the band, ``S0`` and
    ``floor`` by linear least squares on ``[shape, 1]``; the grid point of least Whittle cost,
    in log parameters."""
    n = freq_hz.shape[0]
    p_max, p_min = np.max(psd), np.min(psd)
    best = np.empty(3)
    best_cost = math.inf
    ratio = math.log(freq_hz[n - 1] / freq_hz[0])
    sy = 0.0
    for i in range(n):
        sy += psd[i]
    shape = np.empty(n)
    for g in range(n_grid):
        fc = freq_hz[0] * math.exp(ratio * g / (n_grid - 1))
        sxx = sx = sxy = 0.0
        for i in range(n):
            shape[i] = gain2[i] / (1.0 + (freq_hz[i] / fc) ** 2)
            sxx += shape[i] ** 2
            sx += shape[i]
            sxy += shape[i] * psd[i]
        det = sxx * n - sx**2
        s0 = max((sxy * n - sx * sy) / det, 1e-6 * p_max)
        floor = max((sxx * sy - sx * sxy) / det, 1e-6 * p_min)
        cost = 0.0
        for i in range(n):
            model = s0 * shape[i] + floor
            cost += math.log(model) + psd[i] / model
        if cost < best_cost:
            best_cost = cost
            best[0], best[1], best[2] = math.log(s0), math.log(fc), math.log(floor)
    return best


MAX_READ_OFF_BAND_MULTIPLE = 2.0
"""A 3 dB read-off above this multiple of the top fitted bin is null: beyond it the fitted
Lorentzian falls by less than 1 dB (1 / (1 + (1/2)^2)) inside the band, so the band shows no
roll-off to measure (`lorentzian_cutoff_hz`)."""


def lorentzian_cutoff_hz(freq_hz: np.ndarray, psd: np.ndarray, fit_max_hz: float,
                         gain2: np.ndarray | None = None) -> float:
    """3 dB cutoff (Hz) of ``S0/(1+(f/fc)^2) + floor`` fitted to a PSD seen through ``gain2``
    (``|H(f)|^2`` per bin, default 1), or NaN if no corner was measured.

    Bins from the second non-zero one (the first is shaped by detrending) up to ``fit_max_hz``.
    The fit starts from the best of a log-spaced grid of ``fc`` (``_grid_start``) and is refined
    by maximum likelihood in log parameters (``_whittle_fit``), with ``fc`` kept within a factor
    e^3 of the band and ``S0``, ``floor`` within the PSD's range widened by its own span.

    NaN when the terrain part does not stand above the floor, when the fitted ``fc`` ends at (within
    ``_FC_BOUND_TOL`` in log of) either end of its search, and when the read-off lies above
    `MAX_READ_OFF_BAND_MULTIPLE` times the highest fitted bin. At a bound the likelihood was still
    rising towards it: the spectrum is flat over the band (the corner is somewhere above it) or rolls
    off over all of it (somewhere below), and the number is the search's limit (the top bin times
    e^3: 241 Hz for a band ending at 12 Hz), not the ground's. A corner more than twice the band's
    top lowers the terrain part by less than 1 dB within the bins the fit sees, so no roll-off was
    measured; one just above the top is: a 2.5 s window of the twin's 6 Hz gravel reads 12.9-23.8 Hz
    in about one window in five, the scatter of a real estimate, which calling null would turn into
    a window without evidence. A NaN cutoff is the documented ``null``: calibration leaves it out of
    the cutoff statistics, the paper classifier takes no evidence from the window.
    """
    if len(freq_hz) < 3:
        return math.nan
    df = freq_hz[1] - freq_hz[0]
    band = (freq_hz >= 1.5 * df) & (freq_hz <= fit_max_hz)
    f, p = freq_hz[band], psd[band]
    h2 = np.ones_like(f) if gain2 is None else np.ascontiguousarray(gain2[band])
    if len(f) < 4 or not np.all(p > 0):
        return math.nan
    log_p_min, log_p_max = math.log(p.min()), math.log(p.max())
    span = log_p_max - log_p_min
    lower = np.array([log_p_min - span, math.log(f[0]) - 3.0, log_p_min - span])
    upper = np.array([log_p_max + span, math.log(f[-1]) + 3.0, log_p_max])
    fit = _whittle_fit(_grid_start(f, p, h2, 40), lower, upper, f, p, h2)
    s0_fit, fc_fit, floor_fit = np.exp(fit)
    if s0_fit <= floor_fit or not lower[1] + _FC_BOUND_TOL < fit[1] < upper[1] - _FC_BOUND_TOL:
        return math.nan
    cutoff = fc_fit * math.sqrt((s0_fit + floor_fit) / (s0_fit - floor_fit))
    return float(cutoff) if cutoff <= MAX_READ_OFF_BAND_MULTIPLE * f[-1] else math.nan


@njit(cache=True)
def _mean_std(x):
    """Mean and population standard deviation, two passes (the second over deviations from the
    mean, as ``np.std``), four running sums each so that the adds overlap; no temporaries."""
    n = x.shape[0]
    m = n - n % 4
    s0 = s1 = s2 = s3 = 0.0
    for i in range(0, m, 4):
        s0 += x[i]
        s1 += x[i + 1]
        s2 += x[i + 2]
        s3 += x[i + 3]
    for i in range(m, n):
        s0 += x[i]
    mean = ((s0 + s1) + (s2 + s3)) / n
    s0 = s1 = s2 = s3 = 0.0
    for i in range(0, m, 4):
        d0, d1, d2, d3 = x[i] - mean, x[i + 1] - mean, x[i + 2] - mean, x[i + 3] - mean
        s0 += d0 * d0
        s1 += d1 * d1
        s2 += d2 * d2
        s3 += d3 * d3
    for i in range(m, n):
        d0 = x[i] - mean
        s0 += d0 * d0
    return mean, math.sqrt(((s0 + s1) + (s2 + s3)) / n)


def wheel_stats(torque_nm, cutoff_hz: float, eccentricity_nm: float, direction: float,
                wheel_radius_m: float, normal_load_n: float) -> WheelWindowStats:
    q1, median, q3, low, high, outliers = box_plot(torque_nm)
    mean, std = _mean_std(torque_nm)
    return WheelWindowStats(
        mean_torque_nm=mean,
        std_torque_nm=std,
        q1_nm=q1,
        median_nm=median,
        q3_nm=q3,
        whisker_low_nm=low,
        whisker_high_nm=high,
        outliers_nm=outliers,
        cr=direction * mean / (wheel_radius_m * normal_load_n),
        cutoff_hz=cutoff_hz,
        eccentricity_nm=eccentricity_nm,
    )


def window_features(
    *,
    time_s: np.ndarray,
    rolling_torque_nm: np.ndarray,
    wheel_angle_rad: np.ndarray,
    start_pose: tuple[float, float, float],
    end_pose: tuple[float, float, float],
    distance_m: float,
    sample_period_s: float,
    wheel_radius_m: float,
    normal_load_n: tuple[float, float],
    observer_bandwidths_radps: tuple[float, ...],
    config: SpectrumConfig,
) -> WindowFeatures:
    """All features of one window. Arrays are per sample; the (n, 2) ones are [left, right].

    ``observer_bandwidths_radps``: the first-order low-passes the torque went through (RTOB and
    rolling-torque output bandwidths), divided out of the spectrum and the eccentricity line.
    """
    duration = float(time_s[-1] - time_s[0])
    angle_start = 0.5 * (wheel_angle_rad[0, 0] + wheel_angle_rad[0, 1])
    angle_end = 0.5 * (wheel_angle_rad[-1, 0] + wheel_angle_rad[-1, 1])
    speed = wheel_radius_m * float(angle_end - angle_start) / duration
    direction = 1.0 if speed >= 0 else -1.0
    # block means for the spectrum and the harmonic fit
    q = max(1, math.floor(1.0 / (4.0 * config.keep_max_hz * sample_period_s)))
    # one row per wheel: views of the estimator's history, which stores each signal contiguously
    torque_per_wheel = np.asarray(rolling_torque_nm, dtype=np.float64).T
    torque_blocks, angle_blocks = _block_means(torque_per_wheel, np.asarray(wheel_angle_rad, dtype=np.float64).T, q)
    rotation_hz = abs(speed) / (2.0 * math.pi * wheel_radius_m)
    harmonics = config.harmonics if abs(angle_end - angle_start) >= 2.0 * math.pi else min(config.harmonics, 1)
    line_gain = math.sqrt(float(observer_gain2([rotation_hz], observer_bandwidths_radps, q, sample_period_s)[0]))
    stats, psds = [], []
    freq, gain2 = np.zeros(0), np.zeros(0)
    for i in range(2):
        eccentricity, cleaned = harmonic_fit(torque_blocks[i], angle_blocks[i], harmonics)
        eccentricity /= line_gain
        freq, psd = welch_psd(cleaned, q * sample_period_s, config.segment_s)
        if len(gain2) != len(freq):  # the same bins for both wheels
            gain2 = observer_gain2(freq, observer_bandwidths_radps, q, sample_period_s)
        psds.append(psd)
        cutoff = lorentzian_cutoff_hz(freq, psd, config.fit_max_hz, gain2)
        stats.append(wheel_stats(torque_per_wheel[i], cutoff, eccentricity, direction, wheel_radius_m,
                                 normal_load_n[i]))
    pooled = 0.5 * (psds[0] + psds[1])
    keep = freq <= config.keep_max_hz
    return WindowFeatures(
        t_start_s=float(time_s[0]),
        t_end_s=float(time_s[-1]),
        speed_mps=speed,
        distance_m=float(distance_m),
        start_pose=tuple(float(v) for v in start_pose),
        end_pose=tuple(float(v) for v in end_pose),
        left=stats[0],
        right=stats[1],
        cr=direction * (stats[0].mean_torque_nm + stats[1].mean_torque_nm)
        / (wheel_radius_m * (normal_load_n[0] + normal_load_n[1])),
        cutoff_hz=lorentzian_cutoff_hz(freq, pooled, config.fit_max_hz, gain2),
        spectrum_freq_hz=freq[keep],
        spectrum_psd=pooled[keep] / gain2[keep],
    )
