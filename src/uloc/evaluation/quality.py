"""Data quality checks: range consistency per tag and anchor, anchor ID swaps, label frames,
coverage of the test paths by the training paths, visibility. Used by ``python -m uloc
check-data``; the distances and coverage use the same functions as the evaluation."""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

from uloc.evaluation.scoring import distance_to_training


def distances(pos: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """|p - anchor| for every tag position and anchor: pos (T, tags, 3) -> (T, tags, A)."""
    return np.linalg.norm(pos[:, :, None, :] - anchors[None, None], axis=-1)


def residuals(pos: np.ndarray, ranges: np.ndarray, anchors: np.ndarray, dist: np.ndarray | None = None) -> np.ndarray:
    """range - |p - anchor| where a range was measured, nan elsewhere. pos (T, tags, 3) in the
    anchors' frame, ranges (T, tags, A) -> (T, tags, A); ``dist``: :func:`distances`, if at hand."""
    dist = distances(pos, anchors) if dist is None else dist
    return np.where(ranges > 0, ranges - dist, np.nan)


def residual_table(res: np.ndarray, flag_median: float = 1.0, flag_within: float = 0.5) -> pd.DataFrame:
    """Per tag and anchor: count, median, MAD, fraction within 1 m; flagged when inconsistent."""
    rows = []
    for k in range(res.shape[1]):
        for a in range(res.shape[2]):
            r = res[:, k, a]
            r = r[np.isfinite(r)]
            if not len(r):
                rows.append({"tag": k, "anchor": a, "count": 0})
                continue
            med = float(np.median(r))
            rows.append({"tag": k, "anchor": a, "count": len(r), "median": med,
                         "mad": float(np.median(np.abs(r - med))), "within_1m": float(np.mean(np.abs(r) <= 1.0))})
    table = pd.DataFrame(rows)
    if "median" in table:
        table["flag"] = (table["median"].abs() > flag_median) | (table["within_1m"] < flag_within)
    return table


def anchor_health(res: dict[str, np.ndarray], dist: dict[str, np.ndarray], bias_flag: float = 0.5,
                  min_count: int = 200, min_expected: int = 200, dead_share: float = 0.01) -> pd.DataFrame:
    """Per sequence and anchor, from its range residuals (``res``: name -> (T, tags, A), NaN where
    no range) and the tags' distances to it (``dist``, the same shape): the share of rows it is
    heard in, its median residual, and that less the anchor's median over the other sequences
    (the bias estimate: every anchor reads a little long or short, so only its change against
    its own other drives is a fault). Flagged ``biased`` past ``bias_flag`` m over at least
    ``min_count`` ranges; ``dead`` where, over at least ``min_expected`` rows closer to it than
    the median distance at which the other sequences heard it, it is heard in under
    ``dead_share`` of them (a drive that never comes near an anchor does not flag it)."""
    names = list(res)
    A = next(iter(res.values())).shape[2]
    heard = {n: np.isfinite(r).any(axis=1) for n, r in res.items()}  # (T, A) per sequence
    rows = []
    for n in names:
        others = [m for m in names if m != n]
        for a in range(A):
            r = res[n][:, :, a]
            r = r[np.isfinite(r)]
            rest = np.concatenate([res[m][:, :, a][np.isfinite(res[m][:, :, a])] for m in others] or [np.zeros(0)])
            reach = np.concatenate([dist[m][:, :, a][np.isfinite(res[m][:, :, a])] for m in others] or [np.zeros(0)])
            near = dist[n][:, :, a].min(axis=1) < (np.median(reach) if len(reach) else -np.inf)
            row = {"sequence": n, "anchor": a, "heard_share": float(heard[n][:, a].mean()), "count": len(r),
                   "expected_rows": int(near.sum()),
                   "heard_when_expected": float(heard[n][near, a].mean()) if near.any() else np.nan,
                   "median": float(np.median(r)) if len(r) else np.nan,
                   "others_median": float(np.median(rest)) if len(rest) else np.nan}
            row["bias"] = row["median"] - row["others_median"]
            if row["expected_rows"] >= min_expected and row["heard_when_expected"] < dead_share:
                row["flag"] = "dead"
            elif len(r) >= min_count and np.isfinite(row["bias"]) and abs(row["bias"]) > bias_flag:
                row["flag"] = f"biased {row['bias']:+.2f} m"
            else:
                row["flag"] = ""
            rows.append(row)
    return pd.DataFrame(rows)


def id_permutation(pos: np.ndarray, ranges: np.ndarray, anchors: np.ndarray, min_gain: float = 2.0):
    """The assignment of range columns to anchors that explains the ranges best.

    cost[c, a] = median |range of column c - distance to anchor a| (Hungarian assignment over
    columns and anchors). Returns (assignment (A,), median |residual| as listed, with the best
    assignment, proposed: bool) — proposed when the best assignment differs and cuts the listed
    median by at least ``min_gain`` times."""
    A = ranges.shape[2]
    cost = np.full((A, A), 1e6)
    for c in range(A):
        heard = ranges[:, :, c] > 0
        if not heard.any():
            continue
        d = ranges[:, :, c][heard]
        p = pos[heard]
        for a in range(A):
            cost[c, a] = np.median(np.abs(d - np.linalg.norm(p - anchors[a], axis=1)))
    rows, cols = linear_sum_assignment(cost)
    assign = cols[np.argsort(rows)]
    heard_cols = [c for c in range(A) if cost[c].min() < 1e6]
    listed = float(np.median([cost[c, c] for c in heard_cols])) if heard_cols else float("nan")
    best = float(np.median([cost[c, assign[c]] for c in heard_cols])) if heard_cols else float("nan")
    changed = assign != np.arange(A)
    moved_listed = float(np.median([cost[c, c] for c in np.flatnonzero(changed)])) if changed.any() else 0.0
    moved_best = float(np.median([cost[c, assign[c]] for c in np.flatnonzero(changed)])) if changed.any() else 0.0
    proposed = bool(changed.any() and moved_listed >= min_gain * max(moved_best, 1e-6))
    return assign, listed, best, proposed, cost


def coverage(train_mid: np.ndarray, test_mid: dict[str, np.ndarray], radius: float) -> pd.DataFrame:
    rows = []
    for name, q in test_mid.items():
        d = distance_to_training(train_mid, q)
        rows.append({"sequence": name, "positions": len(q), "median_m": float(np.median(d)),
                     "p95_m": float(np.percentile(d, 95)), "max_m": float(d.max()),
                     f"beyond_{radius:g}m": float(np.mean(d > radius))})
    return pd.DataFrame(rows)


def visibility(name: str, t: np.ndarray, ranges: np.ndarray, bin_s: float = 0.05) -> dict:
    """Anchors heard per bin and per 1 s window, time gaps, per-anchor heard fraction."""
    heard_any = (ranges > 0).any(axis=1)  # (T, A)
    per_bin = heard_any.sum(1)
    sec = np.floor((t - t[0]) / 1.0).astype(int)
    per_sec = pd.DataFrame(heard_any).groupby(sec).any().sum(axis=1).to_numpy()
    dt = np.diff(t)
    out = {"sequence": name, "bins": len(t), "anchors_per_bin_mean": float(per_bin.mean()),
           "bins_under_3": float(np.mean(per_bin < 3)), "anchors_per_1s_min": int(per_sec.min()),
           "anchors_per_1s_median": float(np.median(per_sec)), "gaps_over_75ms": int(np.sum(dt > 1.5 * bin_s)),
           "max_gap_s": float(dt.max()) if len(dt) else 0.0}
    for a in range(heard_any.shape[1]):
        out[f"heard_{a}"] = float(heard_any[:, a].mean())
    return out
