"""Range-only graph optimization (Wang et al. 2017 style) with known anchors.

Unknowns: both tags' positions at every 50 ms step. Factors: range residuals to the anchors
(robust: Huber or Cauchy weights by iteratively reweighted least squares, applied to the range
factors only, so NLOS outliers lose weight while the motion prior and the lever stay quadratic),
the fixed lever between the tags, and a constant-velocity motion prior (second differences
scaled by the step times). Each reweighted problem is solved with
``scipy.optimize.least_squares`` (trf, sparse Jacobian, lsmr) over sliding windows of ``window``
steps overlapping by ``overlap``: each window is small and well conditioned, memory and time stay
linear in the sequence length, and the motion prior's correlation length (seconds) is far
shorter than a window, so little is lost against a full-batch solve. Residuals are whitened by
their sigmas, so the robust loss's threshold ``f_scale`` is in units of sigma.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares


@dataclass
class GOConfig:
    sigma_range: float = 0.3  # m
    sigma_acc: float = 2.0  # m/s^2, constant-velocity prior
    lever: float | None = 0.80  # m between the tags; None: no lever factor
    sigma_lever: float = 0.05  # m
    loss: str = "huber"  # huber | cauchy (on the range factors) | linear (plain least squares)
    f_scale: float = 2.0  # robust threshold, in sigmas of the range noise
    irls_iters: int = 4  # reweighting rounds (robust losses)
    window: int = 400  # steps per solve
    overlap: int = 50
    max_nfev: int = 20
    # start of the steps multilateration could not solve (< 3 anchors): hold the last solved
    # position, or interpolate linearly in time between the solved steps around them
    init_gaps: str = "hold"


def robust_weights(r: np.ndarray, loss: str, c: float) -> np.ndarray:
    """IRLS weights of whitened residuals r for the robust loss (1 = quadratic)."""
    a = np.abs(r)
    if loss == "huber":
        return np.where(a <= c, 1.0, c / np.maximum(a, 1e-12))
    if loss == "cauchy":
        return 1.0 / (1.0 + (r / c) ** 2)
    if loss == "linear":
        return np.ones_like(r)
    raise ValueError(f"loss must be huber|cauchy|linear, got {loss!r}")


def _range_residuals(P, ranges, anchors, scale, offset, cfg: GOConfig):
    heard = ranges > 0  # (T, tags, A)
    dist = np.linalg.norm(P[:, :, None, :] - anchors[None, None], axis=-1)  # (T, tags, A)
    return ((scale * dist + offset - ranges)[heard]) / cfg.sigma_range


def _residuals(x, t, ranges, anchors, scale, offset, cfg: GOConfig, n_tags: int, sqrt_w):
    T = len(t)
    P = x.reshape(T, n_tags, 3)
    res = [_range_residuals(P, ranges, anchors, scale, offset, cfg) * sqrt_w]
    if n_tags == 2 and cfg.lever is not None:
        res.append((np.linalg.norm(P[:, 0] - P[:, 1], axis=-1) - cfg.lever) / cfg.sigma_lever)
    if T >= 3:
        dt = np.diff(t)
        v1 = (P[1:-1] - P[:-2]) / dt[:-1, None, None]
        v2 = (P[2:] - P[1:-1]) / dt[1:, None, None]
        acc = (v2 - v1) / (0.5 * (dt[:-1] + dt[1:]))[:, None, None]
        res.append((acc / cfg.sigma_acc).ravel())
    return np.concatenate(res)


def _sparsity(T, ranges, n_tags, cfg: GOConfig):
    rows, cols = [], []
    r = 0
    heard = np.argwhere(ranges > 0)  # (M, 3): t, tag, anchor
    for t, k, _ in heard:
        base = (t * n_tags + k) * 3
        rows += [r] * 3
        cols += [base, base + 1, base + 2]
        r += 1
    if n_tags == 2 and cfg.lever is not None:
        for t in range(T):
            rows += [r] * 6
            cols += list(range(t * 6, t * 6 + 6))
            r += 1
    if T >= 3:
        for t in range(T - 2):
            for k in range(n_tags):
                for i in range(3):
                    rows += [r] * 3
                    cols += [((t + j) * n_tags + k) * 3 + i for j in range(3)]
                    r += 1
    return sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(r, T * n_tags * 3))


def solve_window(t, ranges, anchors, x0, scale, offset, cfg: GOConfig):
    T, n_tags = ranges.shape[:2]
    sparsity = _sparsity(T, ranges, n_tags, cfg)
    x = x0.ravel().astype(float)
    rounds = 1 if cfg.loss == "linear" else cfg.irls_iters
    for _ in range(rounds):
        r = _range_residuals(x.reshape(T, n_tags, 3), ranges, anchors, scale, offset, cfg)
        sqrt_w = np.sqrt(robust_weights(r, cfg.loss, cfg.f_scale))
        x = least_squares(
            _residuals, x, args=(t, ranges, anchors, scale, offset, cfg, n_tags, sqrt_w),
            jac_sparsity=sparsity, method="trf", tr_solver="lsmr", max_nfev=cfg.max_nfev, x_scale="jac",
        ).x
    return x.reshape(T, n_tags, 3)


def graph_optimize(t, ranges, anchors, init, scale=None, offset=None, cfg: GOConfig | None = None,
                   progress=None) -> np.ndarray:
    """Tag positions (T, tags, 3) from ranges (T, tags, A); init (T, tags, 3), e.g. from
    multilateration. Windows are solved in order, each starting from the previous one's overlap."""
    cfg = cfg or GOConfig()
    T = len(t)
    A = anchors.shape[0]
    scale = np.ones(A) if scale is None else np.asarray(scale, float)
    offset = np.zeros(A) if offset is None else np.asarray(offset, float)
    out = init.astype(float).copy()
    step = max(cfg.window - cfg.overlap, 1)
    starts = list(range(0, max(T - cfg.overlap, 1), step))
    for i, s in enumerate(starts):
        e = min(s + cfg.window, T)
        out[s:e] = solve_window(t[s:e], ranges[s:e], anchors, out[s:e], scale, offset, cfg)
        if progress is not None:
            progress(i + 1, len(starts))
    return out
