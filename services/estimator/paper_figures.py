"""The paper's figures (Fig. 8-17) drawn from arrays with matplotlib's Agg backend.

Each function takes plain numbers (what ``rollmap paper`` measured on the twin) and writes one
PNG; none of them computes anything the caller should assert on, so the numbers reported in
``summary.json`` and the pictures come from the same arrays.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

WHEEL_COLOURS = {"left": "tab:blue", "right": "tab:orange"}


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def fig08_freewheel(path: Path, time_s: np.ndarray, raw_nm: np.ndarray, compensated_nm: np.ndarray) -> Path:
    """Fig. 8: observer output with the wheels lifted, before and after friction compensation."""
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for i, wheel in enumerate(("left", "right")):
        axes[0].plot(time_s, raw_nm[:, i], lw=0.6, color=WHEEL_COLOURS[wheel], label=wheel)
        axes[1].plot(time_s, compensated_nm[:, i], lw=0.6, color=WHEEL_COLOURS[wheel], label=wheel)
    axes[0].set_ylabel("DOB torque, no\ncompensation [N m]")
    axes[1].set_ylabel("RTOB torque, friction\ncompensated [N m]")
    axes[1].set_xlabel("time [s]")
    axes[0].set_title("Fig. 8: freewheel (wheels lifted), several speeds both directions")
    axes[0].legend(loc="upper right")
    return _save(fig, path)


def _estimate_vs_truth(path: Path, time_s, est, true, *, est_label: str, ylabel: str, title: str) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(time_s, true, lw=2, color="0.7", label="twin ground truth")
    ax.plot(time_s, est, lw=1, color="tab:blue", label=est_label)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend()
    return _save(fig, path)


def fig09_position(path: Path, time_s: np.ndarray, x_est_m: np.ndarray, x_true_m: np.ndarray) -> Path:
    """Fig. 9: position response along a straight."""
    return _estimate_vs_truth(path, time_s, x_est_m, x_true_m, est_label="dead reckoning, eq. (16)-(18)",
                              ylabel="x [m]", title="Fig. 9: position response")


def fig10_velocity(path: Path, time_s: np.ndarray, v_est_mps: np.ndarray, v_true_mps: np.ndarray) -> Path:
    """Fig. 10: longitudinal velocity of a 0.1 m/s run."""
    return _estimate_vs_truth(path, time_s, v_est_mps, v_true_mps, est_label="from encoders",
                              ylabel="velocity [m/s]", title="Fig. 10: 0.1 m/s longitudinal velocity profile")


def fig11_rtob_cement(
    path: Path, time_s: np.ndarray, torque_nm: np.ndarray, truth_nm: np.ndarray, ecc_fit_nm: np.ndarray
) -> Path:
    """Fig. 11: RTOB output on polished cement at 0.1 m/s with the eccentricity sinusoid (left wheel)."""
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(time_s, torque_nm, lw=0.5, color="tab:blue", label="RTOB rolling torque (left)")
    ax.plot(time_s, truth_nm, lw=0.5, color="0.6", alpha=0.8, label="twin ground torque (no eccentricity)")
    ax.plot(time_s, ecc_fit_nm, lw=1.5, color="tab:red", label="mean + fitted eccentricity sinusoid")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("torque [N m]")
    ax.set_title("Fig. 11: RTOB output on polished cement, 0.1 m/s")
    ax.legend(loc="upper right", fontsize=8)
    return _save(fig, path)


def fig12_line_fit(
    path: Path, speeds_mps: np.ndarray, means_nm: np.ndarray, slope: float, intercept: float, terrain: str
) -> Path:
    """Fig. 12: mean rolling torque against speed with its least-squares line."""
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(speeds_mps, means_nm, "o", color="tab:blue", label="window means")
    xs = np.linspace(0, max(speeds_mps) * 1.05, 50)
    ax.plot(xs, intercept + slope * xs, color="tab:red", label=f"fit: {intercept:.4f} + {slope:.4f} v")
    ax.set_xlabel("speed [m/s]")
    ax.set_ylabel("mean rolling torque [N m]")
    ax.set_ylim(0, max(means_nm) * 1.3)
    ax.set_title(f"Fig. 12: line fit to rolling torque mean on {terrain}")
    ax.legend()
    return _save(fig, path)


def fig13_two_surfaces(
    path: Path,
    distance_m: np.ndarray,
    torque_nm: np.ndarray,
    true_labels: Sequence[str],
    window_mid_m: np.ndarray,
    window_labels: Sequence[str],
) -> Path:
    """Fig. 13: the robot drives from one surface onto another; torque and classified label."""
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    for i, wheel in enumerate(("left", "right")):
        axes[0].plot(distance_m, torque_nm[:, i], lw=0.4, color=WHEEL_COLOURS[wheel], label=wheel)
    axes[0].set_ylabel("rolling torque [N m]")
    axes[0].legend(loc="upper left")
    names = sorted(set(true_labels) | set(window_labels))
    code = {n: k for k, n in enumerate(names)}
    axes[1].plot(distance_m, [code[n] for n in true_labels], color="0.6", lw=3, label="true")
    axes[1].plot(window_mid_m, [code[n] for n in window_labels], "o", color="tab:red", ms=4, label="classified")
    axes[1].set_yticks(range(len(names)), names)
    axes[1].set_xlabel("distance travelled [m]")
    axes[1].legend(loc="upper left", fontsize=8)
    axes[0].set_title("Fig. 13: WMR went over two surfaces")
    return _save(fig, path)


def fig14_means(path: Path, per_terrain: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> Path:
    """Fig. 14: mean rolling torque per surface against speed."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, (speeds, means) in per_terrain.items():
        ax.plot(speeds, means, "o-", label=name)
    ax.set_xlabel("speed [m/s]")
    ax.set_ylabel("mean rolling torque [N m]")
    ax.set_title("Fig. 14: rolling torque on different surfaces")
    ax.legend(fontsize=8)
    return _save(fig, path)


def fig15_boxplots(path: Path, stats: Mapping[str, dict]) -> Path:
    """Fig. 15: box and whisker plot of RTOB data per surface (stats as matplotlib ``bxp`` dicts)."""
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.bxp([{**s, "label": name} for name, s in stats.items()], showfliers=True, flierprops={"markersize": 2})
    ax.set_ylabel("rolling torque [N m]")
    ax.set_title("Fig. 15: box and whisker plot of RTOB data")
    ax.tick_params(axis="x", labelsize=8)
    return _save(fig, path)


def fig_spectrum(
    path: Path, freq_hz: np.ndarray, psd: np.ndarray, configured_hz: float, own_cutoff_hz: float,
    table1_hz: float, title: str,
) -> Path:
    """Fig. 16/17: spectrum of the RTOB output of one straight with that spectrum's own fitted 3 dB
    cutoff (``own_cutoff_hz``, not drawn if none was found) and, as a separate line, Table 1's
    estimate for the terrain (``table1_hz``, averaged over all the speeds' straights); a cutoff
    that was not found (NaN) is left out."""
    fig, ax = plt.subplots(figsize=(7, 4))
    keep = freq_hz > 0
    ax.loglog(freq_hz[keep], psd[keep], color="tab:blue", lw=1)
    for hz, label, colour, style in (
        (configured_hz, "twin corner", "0.5", "--"),
        (own_cutoff_hz, "3 dB cutoff of this spectrum", "tab:red", "-"),
        (table1_hz, "Table 1 estimate (all speeds)", "tab:green", ":"),
    ):
        if np.isfinite(hz):
            ax.axvline(hz, color=colour, ls=style, label=f"{label} {hz:.2f} Hz")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("PSD [N^2 m^2 / Hz]")
    ax.set_title(title)
    ax.legend()
    return _save(fig, path)
