"""Figures of a test run (matplotlib, files + MLflow artifacts): trajectories coloured by error on
the site map with the anchors, error CDFs per sequence, training and validation curves."""

from __future__ import annotations

import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

log = logging.getLogger("uloc")


def trajectory_plots(out_dir: Path, names, seq, label_mid, err, site=None, to_g=None, unit="m") -> list[Path]:
    """One figure per test sequence: labelled path coloured by the error, on the site image."""
    paths = []
    # the site's map decoded once for all the sequences' figures (decoding it is ~0.2 s a figure)
    show = site is not None and site.map_image is not None and site.map_extent is not None
    image = plt.imread(site.map_image) if show else None
    for i, name in enumerate(names):
        rows = seq == i
        if not rows.any():
            continue
        pts = label_mid[rows]
        if to_g is not None and pts.shape[1] == 3:
            pts = to_g(pts)
        fig, ax = plt.subplots(figsize=(8, 6))
        if image is not None:
            ax.imshow(image, extent=site.map_extent, origin="upper", alpha=0.6)
        if site is not None:
            ax.scatter(site.anchors[:, 0], site.anchors[:, 1], marker="^", c="red", s=60, label="anchors")
            for a, (x, y, _) in enumerate(site.anchors):
                ax.annotate(str(a), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8, color="red")
        sc = ax.scatter(pts[:, 0], pts[:, 1], c=err[rows], s=4, cmap="viridis",
                        vmax=float(np.percentile(err[rows], 98)))
        fig.colorbar(sc, ax=ax, label=f"error [{unit}]")
        ax.set_title(f"{name}: error along the path")
        ax.set_xlabel(f"x [{'m, frame G' if site is not None else 'm'}]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal")
        if site is not None:
            ax.legend(loc="best")
        path = out_dir / f"trajectory_{name}.png"
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        paths.append(path)
    return paths


def error_cdf(out_dir: Path, names, seq, err, unit="m", label="") -> Path:
    fig, ax = plt.subplots(figsize=(6, 4))
    for i, name in enumerate(names):
        e = np.sort(err[seq == i])
        if len(e):
            ax.plot(e, np.arange(1, len(e) + 1) / len(e), label=name)
    ax.set_xscale("log")
    ax.set_xlabel(f"error [{unit}]")
    ax.set_ylabel("fraction of test windows")
    ax.set_title(f"Error CDF {label}".strip())
    ax.grid(True, alpha=0.3)
    ax.legend()
    path = out_dir / "error_cdf.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def curves(out_dir: Path, history: dict[str, list[tuple[int, float]]]) -> Path | None:
    """history: {metric: [(step, value), ...]} (e.g. from MLflow)."""
    keys = [k for k in ("train/loss", "val/rmse", "val/rmse_cm", "train/lr") if history.get(k)]
    if not keys:
        return None
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.2))
    for ax, key in zip(np.atleast_1d(axes), keys, strict=True):
        steps, values = zip(*history[key], strict=True)
        ax.plot(range(len(values)), values, marker=".")
        ax.set_title(key)
        ax.set_xlabel("epoch")
        if key == "train/loss":
            ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
    path = out_dir / "curves.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def estimate_plots(out: Path, est, dm, history: dict[str, list[tuple[int, float]]]) -> list[Path]:
    """A run's figures from its estimates (:class:`uloc.evaluation.estimates.Estimates`):
    trajectories coloured by the error on the site map (where ``dm`` has a site file), the error
    CDF, a reliability plot where there are variances, and the learning curves (``history``, as
    ``uloc.tasks.tracking.metric_history`` reads them). A plotting problem is logged, never
    fatal: figures are a convenience, never worth a run's results."""
    from uloc.evaluation.scoring import UNIT_SCALE

    if not len(est.seq):
        return []
    try:
        out.mkdir(parents=True, exist_ok=True)
        layout = est.layout
        label_mid, pred_mid = layout.midpoints(est.target), layout.midpoints(est.pred)
        err = np.linalg.norm(pred_mid - label_mid, axis=1) * UNIT_SCALE[layout.unit]
        site = dm.site() if hasattr(dm, "site") else None
        to_g = dm.label_to_g(site) if site is not None else None
        paths = trajectory_plots(out, est.names, est.seq, label_mid, err, site, to_g, layout.unit)
        paths.append(error_cdf(out, est.names, est.seq, err, layout.unit, est.name))
        if est.var is not None:
            from uloc.evaluation.uncertainty import (
                midpoint_variance,
                reliability_curve,
                reliability_plot,
            )

            var = midpoint_variance(est.var, layout.num_tags, layout.pos_dim)
            curve = reliability_curve(pred_mid - label_mid, var)
            paths.append(reliability_plot(out / "reliability.png", {"Gaussian head": curve},
                                          f"{est.name} on {dm.name}: calibration"))
        curve = curves(out, history)
        if curve is not None:
            paths.append(curve)
        return paths
    except Exception as exc:
        log.warning("plots skipped: %s: %s", type(exc).__name__, exc)
        return []
