"""Scores beyond the paper's: against the survey-grade truth (frame G) and split by coverage."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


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
