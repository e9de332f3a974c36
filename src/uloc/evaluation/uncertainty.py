"""Scores of predicted uncertainty: Gaussian NLL, calibration (coverage of the predicted σ
regions against what the distribution promises) and sharpness, and a reliability curve.

Every function takes per-window errors ``err`` (N, d) = prediction − label and predicted
variances ``var`` (N, d) per axis (a diagonal Gaussian), in metres. A calibrated model's
normalised squared error ``z² = Σ err² / var`` follows χ²(d): the "kσ region" (the ellipsoid
z ≤ k) holds the fraction ``chi2.cdf(k², d)`` of the errors (3-D: 19.9 % at 1σ, 73.9 % at 2σ;
2-D: 39.3 %, 86.5 %), and each axis alone holds 68.3 % within ±1σ.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

LEVELS = np.linspace(0.05, 0.95, 19)


def nominal_region(k: float, d: int) -> float:
    """The fraction of a d-dimensional Gaussian inside its kσ ellipsoid."""
    return float(stats.chi2.cdf(k * k, d))


def gaussian_scores(err: np.ndarray, var: np.ndarray, scale: float = 1.0) -> dict[str, float]:
    """NLL (nats per window, in metres), observed vs nominal coverage of the 1σ/2σ regions and
    of ±1σ per axis, sharpness (RMS predicted σ over the axes, times ``scale``)."""
    err = np.asarray(err, np.float64)
    var = np.maximum(np.asarray(var, np.float64), 1e-12)
    d = err.shape[1]
    z2 = (err**2 / var).sum(axis=1)
    nll = 0.5 * (z2 + np.log(var).sum(axis=1) + d * np.log(2 * np.pi))
    return {
        "nll": float(nll.mean()),
        "cover_1sigma": float((z2 <= 1.0).mean()),
        "cover_1sigma_nominal": nominal_region(1.0, d),
        "cover_2sigma": float((z2 <= 4.0).mean()),
        "cover_2sigma_nominal": nominal_region(2.0, d),
        "cover_axis_1sigma": float((err**2 <= var).mean()),
        "cover_axis_1sigma_nominal": float(stats.chi2.cdf(1.0, 1)),
        "sharpness": float(np.sqrt(var.mean())) * scale,
    }


def reliability_curve(err: np.ndarray, var: np.ndarray, levels=LEVELS) -> tuple[np.ndarray, np.ndarray]:
    """(nominal levels, observed fractions): for each level p, the fraction of errors inside the
    region that should hold p of them (z² ≤ χ²_d quantile of p)."""
    err = np.asarray(err, np.float64)
    var = np.maximum(np.asarray(var, np.float64), 1e-12)
    z2 = (err**2 / var).sum(axis=1)
    thresholds = stats.chi2.ppf(levels, err.shape[1])
    return np.asarray(levels), np.array([(z2 <= t).mean() for t in thresholds])


def midpoint_variance(var: np.ndarray, num_tags: int, pos_dim: int) -> np.ndarray:
    """Per-axis variance of the tags' midpoint from the tags' variances (N, num_tags * pos_dim),
    treating the tags' errors as independent: Var(mean) = Σ var / K²."""
    return var.reshape(len(var), num_tags, pos_dim).sum(1) / num_tags**2  # numpy or torch


def reliability_plot(path, curves: dict[str, tuple[np.ndarray, np.ndarray]], title: str = ""):
    """Observed vs nominal coverage, one line per estimate (e.g. Gaussian head, seed ensemble)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="calibrated")
    for name, (nominal, observed) in curves.items():
        ax.plot(nominal, observed, marker="o", ms=3, label=name)
    ax.set_xlabel("nominal coverage of the predicted region")
    ax.set_ylabel("observed fraction of test errors inside")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(title or "reliability")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
