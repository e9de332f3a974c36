"""The one scoring path of every estimator (:func:`score`): the paper's metric per sequence, and
the scores beyond it: against the survey-grade truth (frame G), split by coverage of the training
map, and the calibration of predicted variances."""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial import cKDTree

from uloc.evaluation.estimates import Estimates

log = logging.getLogger("uloc")
UNIT_SCALE = {"m": 1.0, "cm": 100.0}


def metric_key(stage: str, unit: str, sequence: str | None = None) -> str:
    """``test/rmse`` (metres) or ``test/rmse_cm`` (centimetres), optionally ``/<sequence>``."""
    key = f"{stage}/rmse" if unit == "m" else f"{stage}/rmse_{unit}"
    return key if sequence is None else f"{key}/{sequence}"


def score(est: Estimates, dm=None) -> dict[str, float]:
    """Every test score of ``est``: the RMSE of the tags' midpoint over the windows' last steps
    (the paper's metric, overall and per sequence, in the layout's unit); with variances the
    Gaussian NLL, calibration and sharpness (:mod:`uloc.evaluation.uncertainty`); with the data
    module ``dm`` the coverage split (its training positions) and, where it has a site file and
    ground truth, the RMSE in frame G."""
    layout = est.layout
    scale = UNIT_SCALE[layout.unit]
    err = layout.midpoints(est.pred) - layout.midpoints(est.target)
    out = {metric_key("test", layout.unit): rmse(err) * scale}
    for i, name in enumerate(est.names):
        rows = est.seq == i
        if rows.any():
            out[metric_key("test", layout.unit, name)] = rmse(err[rows]) * scale
    if est.var is not None:
        from uloc.evaluation.uncertainty import gaussian_scores, midpoint_variance

        var = midpoint_variance(est.var, layout.num_tags, layout.pos_dim)
        out.update({f"test/{k}": v for k, v in gaussian_scores(err, var, scale).items()})
    if dm is not None and len(est.seq):
        out.update(_coverage(est, dm, scale))
        out.update(_frame_g(est, dm, scale))
    return out


def _coverage(est: Estimates, dm, scale: float) -> dict[str, float]:
    radius = getattr(dm, "coverage_radius", None)
    train = dm.train_positions() if radius is not None else None
    if train is None:
        return {}
    layout = est.layout
    return coverage_scores(list(est.names), est.seq, layout.midpoints(est.pred), layout.midpoints(est.target),
                           train, radius, scale)


def _frame_g(est: Estimates, dm, scale: float) -> dict[str, float]:
    site = dm.site() if hasattr(dm, "site") else None
    if site is None or est.layout.pos_dim != 3:
        return {}
    pred = est.pred.reshape(len(est.pred), est.layout.num_tags, 3)
    return frame_g_scores(list(est.names), est.seq, est.t, pred, dm.truth(list(est.names)), dm.label_to_g(site), scale)


def rmse(err: np.ndarray) -> float:
    """sqrt(mean |e|^2) over rows of err (N, dims); nan for no rows."""
    return float(np.sqrt(np.mean(np.sum(err**2, axis=-1)))) if len(err) else float("nan")


def match_times(t: np.ndarray, t_ref: np.ndarray, tol: float = 1e-3) -> np.ndarray:
    """Index into t_ref of the row at each t (within tol seconds), -1 where none."""
    idx = np.clip(np.searchsorted(t_ref, t), 1, max(len(t_ref) - 1, 1))
    left, right = idx - 1, idx
    best = np.where(np.abs(t_ref[left] - t) <= np.abs(t_ref[right] - t), left, right)
    return np.where(np.abs(t_ref[best] - t) <= tol, best, -1)


def frame_g_scores(names: list[str], seq: np.ndarray, t: np.ndarray, pred: np.ndarray, reference: dict,
                   to_g, scale: float = 1.0) -> dict[str, float]:
    """RMSE of the predicted tag midpoint mapped into G against the truth (3-D and xy-only).

    pred: (N, tags, 3) in the label frame; reference: {name: (t_ref, pos_ref (T, tags, 3) in G)};
    to_g: label frame -> G. Rows without a truth row at the same time are left out (counted)."""
    out: dict[str, float] = {}
    errs, errs_xy = [], []
    matched = 0
    for i, name in enumerate(names):
        rows = seq == i
        if name not in reference or not rows.any():
            continue
        t_ref, pos_ref = reference[name]
        j = match_times(t[rows], t_ref)
        ok = j >= 0
        matched += int(ok.sum())
        p = to_g(pred[rows][ok]).mean(axis=1)
        q = pos_ref[j[ok]].mean(axis=1)
        e = (p - q) * scale
        errs.append(e)
        errs_xy.append(e[:, :2])
        out[f"test/rmse_G/{name}"] = rmse(e)
        out[f"test/rmse_G_xy/{name}"] = rmse(e[:, :2])
    if errs:
        out["test/rmse_G"] = rmse(np.concatenate(errs))
        out["test/rmse_G_xy"] = rmse(np.concatenate(errs_xy))
        out["test/frac_matched_G"] = matched / max(len(seq), 1)
    return out


def distance_to_training(train_positions: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Distance (m) from each query position to the nearest training position."""
    return cKDTree(train_positions).query(query, k=1)[0]


def coverage_scores(names: list[str], seq: np.ndarray, pred_mid: np.ndarray, label_mid: np.ndarray,
                    train_positions: np.ndarray, radius: float, scale: float = 1.0) -> dict[str, float]:
    """RMSE for test windows whose labelled position is within ``radius`` of some training
    position (covered) and beyond it (uncovered), per sequence and overall, with the fractions."""
    dist = distance_to_training(train_positions, label_mid)
    err = (pred_mid - label_mid) * scale
    far = dist > radius
    out: dict[str, float] = {}
    for i, name in enumerate([*names, None]):
        rows = np.ones(len(seq), bool) if name is None else seq == i
        if not rows.any():
            continue
        suffix = "" if name is None else f"/{name}"
        out[f"test/frac_uncovered{suffix}"] = float(far[rows].mean())
        out[f"test/rmse_covered{suffix}"] = rmse(err[rows & ~far])
        out[f"test/rmse_uncovered{suffix}"] = rmse(err[rows & far])
    return {k: v for k, v in out.items() if v == v}  # drop nan (an empty part)
