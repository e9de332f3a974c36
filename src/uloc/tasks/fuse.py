"""``fuse``: a learned model and a geometric estimate combined per window, scored like ``fit``.

    python -m uloc fuse learned=<fit run>/predictions.csv geometry=<baseline run>/predictions.csv data=mcd

A learner that maps ranges to places cannot be right where it never trained; range geometry
with known anchors (GO) is right there, but worse where the learner is good. The rule, using
only what is known at run time (never the test labels):

* take the geometric estimate for a window when it lies farther than ``radius`` from every
  training position (the learner is off its map: it can only return a place it knows) and the
  geometry is well posed there: in at least ``min_heard_frac`` of the window's rows some tag
  hears ``heard_anchors`` or more anchors (with fewer, multilateration holds its last estimate
  and GO drifts, so "off the map" may be GO's error, not the vehicle's position);
* with a Gaussian head, optionally also when the learner's own σ (RMS over the axes of the
  midpoint) exceeds ``sigma_max``;
* otherwise the learner's.

Both files must cover the same test windows (the ``predictions.csv`` that ``fit``/``test`` and
``baseline`` write for one data config). The result is a run tagged ``model=<learned>+<geometry>``
with the same metrics, files and MLflow logging as ``fit``, so ``report`` puts it in the table.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from uloc.errors import ULocError
from uloc.evaluation.estimates import Estimates, Layout, positions
from uloc.evaluation.scoring import distance_to_training
from uloc.tasks import builders, reporting, resources, tracking


def well_posed(dm, heard_anchors: int) -> np.ndarray:
    """Per test window: the fraction of its rows in which some tag hears >= ``heard_anchors``."""
    split = dm.splits["test"]
    a = dm.n_anchors
    ranges = split.x[:, : dm.num_tags * a].reshape(len(split.x), dm.num_tags, a)
    ok = ((ranges > 0).sum(axis=2) >= heard_anchors).any(axis=1)
    rows = split.starts[:, None] + np.arange(dm.seq_len)
    return ok[rows].mean(axis=1)


def fuse_predictions(learned: pd.DataFrame, geometry: pd.DataFrame, dm, train_mid: np.ndarray,
                     radius: float, sigma_max: float | None, posed: np.ndarray | None = None,
                     min_heard_frac: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(fused positions (N, O), mask of the windows that took the geometric estimate);
    ``posed``: :func:`well_posed` per window."""
    if len(learned) != len(geometry) or not (learned[["sequence", "t"]].values == geometry[["sequence", "t"]].values).all():
        raise ULocError("learned and geometry predictions cover different test windows (same data config?)")
    layout = Layout.of(dm)
    lp, gp = positions(learned, layout, "pred", "learned"), positions(geometry, layout, "pred", "geometry")
    off_map = distance_to_training(train_mid, dm.midpoints(gp)) > radius
    use_geo = off_map if posed is None else off_map & (posed >= min_heard_frac)
    if sigma_max is not None and any(c.startswith("std_pt") for c in learned.columns):
        std = positions(learned, layout, "std", "learned")
        var_mid = (std.reshape(len(std), dm.num_tags, dm.pos_dim) ** 2).sum(1) / dm.num_tags**2
        use_geo = use_geo | (np.sqrt(var_mid.mean(1)) > sigma_max)
    return np.where(use_geo[:, None], gp, lp), use_geo


def fuse(cfg):
    resources.quiet_known_warnings()
    learned = Estimates.read_frame(cfg.learned, "learned")
    geometry = Estimates.read_frame(cfg.geometry, "geometry")
    dm = builders.build_datamodule(cfg.data)
    dm.set_scaler({"x_min": np.zeros(1), "x_span": np.ones(1), "y_min": np.zeros(1), "y_span": np.ones(1)})
    dm.setup("test")
    split = dm.splits["test"]
    base = Estimates.from_frame(learned, dm, f"learned={cfg.learned}")
    train_mid = dm.train_positions()
    if train_mid is None:
        raise ULocError("fuse needs the training sequences (their positions define the map)")
    radius = float(cfg.radius if cfg.radius is not None else dm.coverage_radius or 10.0)
    sigma_max = None if cfg.sigma_max is None else float(cfg.sigma_max)
    posed = well_posed(dm, int(cfg.heard_anchors))
    pred, use_geo = fuse_predictions(learned, geometry, dm, train_mid, radius, sigma_max, posed,
                                     float(cfg.min_heard_frac))
    extra = {"fuse/frac_geometry": float(use_geo.mean())}
    for i, name in enumerate(split.names):
        extra[f"fuse/frac_geometry/{name}"] = float(use_geo[split.seq_ids == i].mean())
    name = (f"{reporting.run_name(str(cfg.learned), cfg.learned_name, 'model.name')}+"
            f"{reporting.run_name(str(cfg.geometry), cfg.geometry_name, 'method')}")
    print(f"[uloc] fused: geometry taken for {100 * extra['fuse/frac_geometry']:.1f} % of the windows "
          f"(off the training map by > {radius:g} m with >= {cfg.heard_anchors} anchors heard in >= "
          f"{100 * float(cfg.min_heard_frac):g} % of the rows" + (f", or learner σ > {sigma_max:g} m" if sigma_max else "")
          + ")", flush=True)
    est = base.with_pred(pred).renamed(name)
    metrics = reporting.finish_run(cfg, est, dm, tracking.run_tags(cfg, dm, name), extra)
    return metrics, {"datamodule": dm, "estimates": est}
