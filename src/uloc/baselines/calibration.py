"""Anchor self-calibration from labelled training data: each anchor's position and its ranging
model d = scale * |p - anchor| + offset, by robust least squares (``scipy.optimize.least_squares``,
Huber loss) over every (labelled tag position, range) pair of the training sequences."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares


@dataclass
class Calibration:
    anchors: np.ndarray  # (A, 3) in the labels' frame
    scale: np.ndarray  # (A,)
    offset: np.ndarray  # (A,)
    n_ranges: np.ndarray  # (A,) ranges used
    rms_residual: np.ndarray  # (A,) m


def calibrate_anchors(positions: np.ndarray, ranges: np.ndarray, f_scale: float = 0.5,
                      fit_scale: bool = True) -> Calibration:
    """positions (R, tags, 3) labelled tag positions; ranges (R, tags, A), 0 = none."""
    A = ranges.shape[2]
    anchors = np.full((A, 3), np.nan)
    scale, offset = np.ones(A), np.zeros(A)
    counts, rms = np.zeros(A, int), np.full(A, np.nan)
    for a in range(A):
        mask = ranges[:, :, a] > 0
        p = positions[mask]  # (M, 3)
        d = ranges[:, :, a][mask]
        counts[a] = len(d)
        if len(d) < 10:
            continue
        # start: the labelled positions with the shortest ranges, lifted by their mean range
        near = np.argsort(d)[: max(10, len(d) // 50)]
        q0 = p[near].mean(0)
        q0[2] += 1.0

        def resid(x, p=p, d=d):
            s, b = (x[3], x[4]) if fit_scale else (1.0, x[3])
            return s * np.linalg.norm(p - x[:3], axis=1) + b - d

        x0 = np.r_[q0, 1.0, 0.0] if fit_scale else np.r_[q0, 0.0]
        res = least_squares(resid, x0, loss="huber", f_scale=f_scale, method="trf")
        anchors[a] = res.x[:3]
        if fit_scale:
            scale[a], offset[a] = res.x[3], res.x[4]
        else:
            offset[a] = res.x[3]
        rms[a] = float(np.sqrt(np.mean(res.fun**2)))
    return Calibration(anchors, scale, offset, counts, rms)
