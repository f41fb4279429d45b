"""Terrain classification: window features -> posterior over the library's terrains + ``unknown``.

Two observation models, both Gaussian class-conditional likelihoods built from the library:

- ``"paper"``, the baseline: the paper's two signatures, C_r (eq. (6), from the RTOB mean,
  Fig. 14) and the 3 dB cutoff of the torque spectrum (Table 1), each an independent Gaussian
  with the library's per-terrain mean and standard deviation.
- ``"rich"``: a full-covariance Gaussian on ``RICH_FEATURES``: log C_r and the log relative
  texture spectrum in five octave bands (0.5-16 Hz), all dimensionless ground properties. The
  bands carry both the roughness and the corner frequency without a fragile 3 dB read-off from
  a 5 s periodogram (which fails outright on some windows); log scale makes multiplicative
  spreads symmetric, the full covariance captures that neighbouring bands move together.

``unknown`` is an explicit hypothesis whose likelihood is set from the terrains' densities at
their Mahalanobis gate radii (the ``gate_quantile`` of the chi-square, or for the rich model of
the Hotelling F distribution for the number of calibration windows) so that a window outside every
terrain's gate is more likely ``unknown`` than anything in the library, a window inside one is not
(``observation_log_likelihoods``).

Smoothing along the path is a forward HMM/Bayes filter over the same states: between two
windows the terrain is redrawn (uniformly over all states) with probability
``1 - exp(-distance_m / patch_length_m)``, so brief ambiguous windows follow their neighbours while a
real transition is taken after one or two clearly different windows. The filter state is
explicit (``TerrainClassifier``) so a robot can classify window by window as they arrive.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.special import logsumexp
from scipy.stats import chi2
from scipy.stats import f as f_dist

from services.estimator.library import UNKNOWN, TerrainLibrary

METHODS = ("rich", "paper")
# Octave bands of the relative texture spectrum: PSD / (mean rolling torque)^2, in 1/Hz. Its level
# is the surface roughness (texture RMS relative to C_r N R), its shape the corner frequency, and
# both are dimensionless properties of the ground. The top band reaches into the encoder
# quantisation noise that rises above about 12 Hz (a robot property): it still separates the fast
# textures (gravel, cement) on one robot, but robots with other encoders need their own windows
# in the library statistics (C_r and the lower bands carry over).
SPECTRAL_BANDS_HZ = ((0.5, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, 8.0), (8.0, 16.0))
RICH_FEATURES = ("log_cr", *(f"log_rel_psd_{lo:g}_{hi:g}_hz" for lo, hi in SPECTRAL_BANDS_HZ))
_FLOOR = 1e-300


def _log_pos(x: float) -> float:
    return math.log(x) if (x > _FLOOR and math.isfinite(x)) else math.nan


def relative_band_psd(freq_hz: np.ndarray, psd: np.ndarray, mean_torque_nm: float) -> np.ndarray:
    """Mean PSD in each of ``SPECTRAL_BANDS_HZ`` divided by the squared mean torque (1/Hz)."""
    freq_hz = np.asarray(freq_hz, dtype=float)
    psd = np.asarray(psd, dtype=float)
    out = np.full(len(SPECTRAL_BANDS_HZ), math.nan)
    for i, (lo, hi) in enumerate(SPECTRAL_BANDS_HZ):
        band = (freq_hz >= lo) & (freq_hz <= hi)
        if band.any():
            out[i] = float(np.mean(psd[band])) / max(mean_torque_nm**2, _FLOOR)
    return out


def rich_feature_vector(window) -> np.ndarray:
    """The rich classifier's features of one ``WindowFeatures``, in ``RICH_FEATURES`` order."""
    mean_torque = 0.5 * (abs(window.left.mean_torque_nm) + abs(window.right.mean_torque_nm))
    bands = relative_band_psd(window.spectrum_freq_hz, window.spectrum_psd, mean_torque)
    return np.array([_log_pos(window.cr), *(_log_pos(b) for b in bands)])


def paper_feature_vector(window) -> np.ndarray:
    """The paper's signatures: C_r (eq. (6)) and the 3 dB cutoff (Table 1)."""
    return np.array([float(window.cr), float(window.cutoff_hz)])


def feature_matrix(windows: Sequence, method: str) -> np.ndarray:
    fn = rich_feature_vector if method == "rich" else paper_feature_vector
    return np.array([fn(w) for w in windows], dtype=float).reshape(len(windows), -1)


@dataclass(frozen=True)
class GaussianClasses:
    """Class-conditional Gaussians: means (K,k), inverse covariances (K,k,k), log-determinants,
    and each class's Mahalanobis gate ``gate_d2`` (K,) beyond which a window is ``unknown``;
    ``window_s`` (K,) the mean calibration window duration (NaN: not recorded, no scaling)."""

    names: tuple[str, ...]
    means: np.ndarray
    inv_covs: np.ndarray
    log_dets: np.ndarray
    gate_d2: np.ndarray
    window_s: np.ndarray | None = None

    @property
    def dim(self) -> int:
        return self.means.shape[1]


# Gate quantile: a window pooled over the paper's speeds is a mixture with heavier tails than
# one Gaussian; at 0.999, 4 of 120 known 0.1 m/s twin windows fell outside (at 5.3-5.5 sigma),
# at 0.9999 none did, while left-out surfaces sit at 8 sigma or more from every other terrain.
DEFAULT_GATE_QUANTILE = 0.9999
# Prior strength (in windows) of the pooled within-terrain covariance behind each terrain's own.
RICH_PRIOR_WINDOWS = len(RICH_FEATURES) + 2


def shrinkage_target(pooled: np.ndarray) -> np.ndarray:
    """The covariance every terrain's own is shrunk toward: the pooled within-terrain one, or, when
    that is singular, its diagonal (the per-feature variances pooled over the terrains).

    The pooled covariance is singular when the library holds fewer degrees of freedom (sum of n - 1)
    than features, e.g. one terrain calibrated from 3-5 windows: its 2-4 windows' differences span
    only that many directions, and a fresh window of the same surface, off that subspace by its
    ordinary scatter, would be tens of sigma away (only the ridge would stand between it and an
    infinite distance). Every per-feature variance is still estimated, so the diagonal keeps each
    feature's spread and drops only the correlations that cannot be estimated yet.
    """
    k = pooled.shape[0]
    return pooled if np.linalg.matrix_rank(pooled, hermitian=True) == k else np.diag(np.diag(pooled))


def gaussian_classes(library: TerrainLibrary, method: str, *, gate_quantile: float = DEFAULT_GATE_QUANTILE,
                     ridge_frac: float = 1e-3) -> GaussianClasses:
    """Build the observation model of ``method`` from the library's statistics.

    ``paper``: independent Gaussians on C_r and cutoff with the library's std, chi-square gate.
    ``rich``: each terrain's covariance is shrunk toward the covariance pooled over all terrains
    (in log features the spread of a periodogram band or of C_r is nearly the same on every
    surface, so a terrain calibrated from a few windows borrows the others' shape), or toward its
    diagonal while the library has too few windows for it to be invertible (``shrinkage_target``), inflated to
    the predictive ``(n+1)/n`` of a new window, with a Hotelling (F-distribution) gate for the
    effective number of windows instead of the chi-square one that would assume it known exactly.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    if not library.terrains:
        raise ValueError("the terrain library holds no terrains")
    names = tuple(library.terrains)
    sigs = list(library.terrains.values())
    with np.errstate(all="ignore"):  # overflow and underflow are refused below, by name
        if method == "paper":
            fields = ("cr_mean/cutoff_hz_mean", "cr_std/cutoff_hz_std")
            means = np.array([[s.cr_mean, s.cutoff_hz_mean] for s in sigs])
            covs = np.array([np.diag(np.square([s.cr_std, s.cutoff_hz_std])) for s in sigs])
            gate_d2 = np.full(len(sigs), float(chi2.ppf(gate_quantile, 2)))
        else:
            if tuple(library.feature_names) != RICH_FEATURES:
                raise ValueError(
                    f"library feature_names {library.feature_names} do not match this classifier's {RICH_FEATURES}; "
                    "recalibrate the library"
                )
            fields = ("feature_mean", "feature_cov (shrunk toward the one pooled over all terrains)")
            k = len(RICH_FEATURES)
            means = np.array([s.feature_mean for s in sigs], dtype=float)
            sample = np.array([s.feature_cov for s in sigs], dtype=float)
            n = np.array([s.n_windows for s in sigs], dtype=float)
            dof = n - 1.0
            target = shrinkage_target(np.tensordot(dof, sample, axes=1) / dof.sum())
            m = dof + RICH_PRIOR_WINDOWS
            covs = (dof[:, None, None] * sample + RICH_PRIOR_WINDOWS * target) / m[:, None, None]
            covs = covs * ((n + 1.0) / n)[:, None, None]
            # A small ridge keeps a nearly singular covariance invertible.
            covs = covs + ridge_frac * np.trace(covs, axis1=1, axis2=2)[:, None, None] / k * np.eye(k)
            gate_d2 = k * m / (m - k + 1.0) * f_dist.ppf(gate_quantile, k, m - k + 1.0)
        window_s = np.array([s.window_s_mean if s.window_s_mean is not None else math.nan for s in sigs])
        return _usable_classes(names, means, covs, np.asarray(gate_d2, dtype=float), window_s, method, fields)


def _usable_classes(names: tuple[str, ...], means: np.ndarray, covs: np.ndarray, gate_d2: np.ndarray,
                    window_s: np.ndarray, method: str, fields: tuple[str, str]) -> GaussianClasses:
    """``GaussianClasses`` of these covariances, or ValueError naming the terrain and library field whose
    numbers, finite in the file but absurd (a std of 1e200, a mean of 1e308), would overflow to an
    infinite variance, a zero one, or a window distance of inf or NaN: the classifier would then
    crash or call every window by a NaN probability, far from the number that caused it."""
    mean_field, spread_field = fields
    finite_covs = np.all(np.isfinite(covs), axis=(1, 2))
    sign, log_dets = np.linalg.slogdet(np.where(finite_covs[:, None, None], covs, np.eye(covs.shape[1])))
    for name, ok, s, log_det in zip(names, finite_covs, sign, log_dets):
        if not (ok and s > 0 and np.isfinite(log_det)):
            raise ValueError(f"terrain {name!r}: {spread_field} give the {method} classifier no finite, positive "
                             "definite covariance (a variance overflows or underflows to 0)")
    inv_covs = np.linalg.inv(covs)
    for name, inv in zip(names, inv_covs):
        if not np.all(np.isfinite(inv)):
            raise ValueError(f"terrain {name!r}: {spread_field} are too small for the {method} classifier: "
                             "the inverse covariance overflows")
    classes = GaussianClasses(names, means, inv_covs, log_dets, gate_d2, window_s)
    from_origin = mahalanobis_sq(np.zeros((1, classes.dim)), classes)[0]
    for name, d2 in zip(names, from_origin):  # first, so that a huge mean is named, not the terrains it is far from
        if not np.isfinite(d2):
            raise ValueError(f"terrain {name!r}: {mean_field} is too large for the {method} classifier: "
                             f"a window's squared distance to it over its {spread_field} overflows")
    apart = np.argwhere(~np.isfinite(mahalanobis_sq(means, classes)))  # (window's terrain, class) pairs
    if apart.size:
        j, i = apart[0]
        raise ValueError(f"terrains {names[j]!r} and {names[i]!r}: a window at the {mean_field} of the first is at "
                         f"an infinite squared distance from the second over its {spread_field} ({method} classifier)")
    return classes


def mahalanobis_sq(x: np.ndarray, classes: GaussianClasses) -> np.ndarray:
    """Squared Mahalanobis distance of each row of ``x`` (n,k) to each class -> (n,K)."""
    diff = x[:, None, :] - classes.means[None, :, :]
    return np.einsum("nki,kij,nkj->nk", diff, classes.inv_covs, diff)


def no_evidence(x: np.ndarray) -> np.ndarray:
    """Rows of ``x`` with a non-finite feature: windows that say nothing about the terrain.

    For the filter such a window is a missing observation, equally likely under every state, so it
    carries its belief through it (decaying with the distance driven) instead of being reset to a
    certain ``unknown``: a window of the paper method whose 3 dB read-off found no corner used to
    wipe out a p(gravel) of 0.99 before it. The window itself is still reported ``unknown``: a
    label it gives no evidence for would be a guess (at a run's start, a uniform belief's first
    state), and the mapper would fuse it as evidence."""
    return ~np.all(np.isfinite(x), axis=1)


def observation_log_likelihoods(
    x: np.ndarray, classes: GaussianClasses, duration_s: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per window log-likelihood of every terrain plus ``unknown`` (last column), and d^2 to the nearest.

    ``unknown`` keeps the documented rule exactly: a window outside every terrain's gate is more
    likely ``unknown`` than any terrain, a window inside some gate is not. With ``g_j`` terrain j's
    density at its own gate and ``l_j`` its density at the window, ``l_j >= g_j`` exactly inside
    that gate, and ``unknown``'s log-likelihood is ``min(max_j g_j, max_j l_j - max_j (l_j - g_j))``:
    outside every gate the last term is negative and ``max_j g_j > max_j l_j``, so both bounds lie
    above every terrain; inside a gate the second is at most ``max_j l_j``. Deep inside one terrain's
    gate and far from the others it is that terrain's gate density (the single-terrain picture);
    it is continuous in the window, so the posterior does not jump where the nearest terrain changes.
    (Taking the gate density of the terrain nearest relative to its gate instead let a tighter
    terrain, itself outside its gate, beat ``unknown``.)

    A window shorter than the terrain's calibration windows (``duration_s``) gets the covariance
    scaled up by the ratio (means and spectra average over fewer samples). Rows with a non-finite
    feature (a 3 dB read-off that measured no corner) carry no terrain evidence: they are
    ``unknown``, and `TerrainClassifier`'s filter carries its belief through them (`no_evidence`).
    """
    k = classes.dim
    scale = np.ones((len(x), len(classes.names)))
    if duration_s is not None and classes.window_s is not None:
        ratio = classes.window_s[None, :] / np.asarray(duration_s, dtype=float)[:, None]
        scale = np.where(np.isfinite(ratio), np.maximum(ratio, 1.0), 1.0)
    finite = ~no_evidence(x)
    d2 = mahalanobis_sq(np.where(finite[:, None], x, 0.0), classes) / scale  # non-finite rows: replaced below
    norm = -0.5 * (classes.log_dets[None, :] + k * np.log(scale) + k * math.log(2 * math.pi))
    ll = norm - 0.5 * d2
    at_gate = norm - 0.5 * classes.gate_d2[None, :]
    depth = 0.5 * (classes.gate_d2[None, :] - d2)  # ll - at_gate: > 0 inside the gate
    ll_unknown = np.minimum(at_gate.max(axis=1), ll.max(axis=1) - depth.max(axis=1))
    ll = np.where(finite[:, None], ll, -np.inf)
    ll_unknown = np.where(finite, ll_unknown, 0.0)
    return np.column_stack([ll, ll_unknown]), np.where(finite, d2.min(axis=1), np.inf)


def switch_probability(distance_m: np.ndarray, patch_length_m: float) -> np.ndarray:
    """Probability that the terrain changed over ``distance_m`` (exponential patch lengths)."""
    return -np.expm1(-np.maximum(np.asarray(distance_m, dtype=float), 0.0) / patch_length_m)


def forward_filter(log_lik: np.ndarray, switch_prob: np.ndarray, log_prior: np.ndarray) -> np.ndarray:
    """HMM forward pass in log space: log posterior (n,S) given log-likelihoods (n,S).

    Transition: with probability ``p`` the state is redrawn uniformly (``p = 1`` after a gap
    or a new log: the filter restarts), otherwise it stays.
    ``log_prior`` is the filter state before the first row (the previous chunk's last posterior).
    """
    n, s = log_lik.shape
    out = np.empty_like(log_lik)
    state = log_prior
    for i in range(n):
        p = float(np.clip(switch_prob[i], 0.0, 1.0)) * (s - 1) / s  # p = 1: forget everything
        prob = np.exp(state)
        predicted = np.log((1.0 - p) * prob + p / (s - 1) * (1.0 - prob) + 1e-300)
        post = predicted + log_lik[i]
        state = post - logsumexp(post)
        out[i] = state
    return out


@dataclass(frozen=True)
class Classification:
    label: str
    probabilities: dict[str, float]
    method: str
    mahalanobis_nearest: float  # distance (in standard deviations) to the nearest signature

    def to_dict(self) -> dict:
        return {
            "label": self.label,
            "probabilities": self.probabilities,
            "method": self.method,
            "mahalanobis_nearest": self.mahalanobis_nearest if math.isfinite(self.mahalanobis_nearest) else None,
        }


@dataclass
class TerrainClassifier:
    """Streaming classifier with explicit filter state (the last posterior and where it ended)."""

    library: TerrainLibrary
    method: str = "rich"
    smooth: bool = True
    patch_length_m: float = 5.0
    gate_quantile: float = DEFAULT_GATE_QUANTILE
    log_state: np.ndarray | None = field(default=None, repr=False)
    last_end_xy_m: tuple[float, float] | None = None
    last_end_time_s: float | None = None

    def __post_init__(self) -> None:
        self._classes = gaussian_classes(self.library, self.method, gate_quantile=self.gate_quantile)
        self.states = (*self._classes.names, UNKNOWN)

    def _step_distances(self, windows: Sequence) -> np.ndarray:
        """Distance since the previous window's end: its own length plus any gap; a reset is inf."""
        out = np.empty(len(windows))
        end_xy, end_t = self.last_end_xy_m, self.last_end_time_s
        for i, w in enumerate(windows):
            d = float(w.distance_m)
            if end_xy is None or end_t is None or w.t_start_s < end_t - 1e-9:
                d = math.inf
            else:
                d += math.hypot(w.start_pose[0] - end_xy[0], w.start_pose[1] - end_xy[1])
            out[i] = d
            end_xy, end_t = (w.end_pose[0], w.end_pose[1]), w.t_end_s
        return out

    def classify(self, windows: Sequence) -> list[Classification]:
        if not windows:
            return []
        x = feature_matrix(windows, self.method)
        duration = np.array([w.t_end_s - w.t_start_s for w in windows])
        log_lik, d2 = observation_log_likelihoods(x, self._classes, duration)
        s = log_lik.shape[1]
        uniform = np.full(s, -math.log(s))
        if self.smooth:
            steps = self._step_distances(windows)
            prior = uniform if self.log_state is None else self.log_state
            missing = no_evidence(x)
            log_post = forward_filter(np.where(missing[:, None], 0.0, log_lik),
                                      switch_probability(steps, self.patch_length_m), prior)
            self.log_state = log_post[-1].copy()
            log_post[missing] = log_lik[missing]  # reported as they are on their own: unknown
        else:
            log_post = log_lik + uniform
            log_post = log_post - logsumexp(log_post, axis=1, keepdims=True)
        last = windows[-1]
        self.last_end_xy_m, self.last_end_time_s = (last.end_pose[0], last.end_pose[1]), last.t_end_s
        post = np.exp(log_post)
        return [
            Classification(
                label=self.states[int(np.argmax(row))],
                probabilities={name: float(p) for name, p in zip(self.states, row)},
                method=self.method,
                mahalanobis_nearest=float(math.sqrt(dist)) if math.isfinite(dist) else math.inf,
            )
            for row, dist in zip(post, d2)
        ]


def classify_windows(
    windows: Sequence, library: TerrainLibrary, *, method: str = "rich", smooth: bool = True, **options
) -> list[Classification]:
    """Classify a sequence of ``WindowFeatures`` (in path order) against ``library``."""
    return TerrainClassifier(library, method=method, smooth=smooth, **options).classify(windows)
