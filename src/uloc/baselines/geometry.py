"""Per-step robust multilateration (vectorized Gauss-Newton with Huber IRLS weights).

Rule for steps with few anchors (per tag): with >= 4 anchors heard, solve x, y, z; with 3, solve
x, y with z from the previous solved step (the anchors of a large flat site constrain z poorly
anyway); with fewer than 3, hold the previous estimate (the first steps before any solve take
the first solution). Solving 2-anchor steps too (x, y, branch chosen by the previous step)
measured worse on MCD with GO (docs/experiments.md, Classical geometry), so they are held. Ranges
follow d = scale * |p - anchor| + offset (scale 1, offset 0 for surveyed anchors).
"""

from __future__ import annotations

import numpy as np


def huber_weights(r: np.ndarray, delta: float) -> np.ndarray:
    a = np.abs(r)
    return np.where(a <= delta, 1.0, delta / np.maximum(a, 1e-12))


def _gauss_newton(p, heard, dist, anchors, delta, iters, full):
    """Vectorized IRLS Gauss-Newton from starts p (T, 3); returns (p, robust cost (T,)).

    Each step iterates until its own update is below 1 µm (or ``iters``): the steps that have
    converged leave the batch, so a few slow steps do not keep the whole sequence iterating."""
    p = np.array(p, float)
    act = np.flatnonzero(heard.sum(1) >= 3)  # the steps still iterating (fewer than 3 anchors: held)
    for _ in range(iters):
        if not len(act):
            break
        h, q = heard[act], p[act]
        diff = q[:, None, :] - anchors[None]  # (T, A, 3)
        norm = np.sqrt(np.einsum("tai,tai->ta", diff, diff)) + 1e-9
        r = np.where(h, norm - dist[act], 0.0)
        w = h * huber_weights(r, delta)
        J = diff / norm[..., None]  # (T, A, 3)
        JtW = J * w[..., None]
        # the normal equations per step as batched (3, A) @ (A, 3) products: ~7x faster than the
        # equivalent einsum, which does not dispatch this contraction to BLAS
        H = np.matmul(JtW.transpose(0, 2, 1), J)
        g = np.einsum("tai,ta->ti", JtW, r)
        # 3-anchor steps: x, y only (z row/col replaced by identity)
        flat = ~full[act]
        H[flat, 2, :] = 0.0
        H[flat, :, 2] = 0.0
        H[flat, 2, 2] = 1.0
        g[flat, 2] = 0.0
        H += 1e-6 * np.eye(3)
        step = np.linalg.solve(H, g[..., None])[..., 0]
        p[act] = q - step
        act = act[np.abs(step).max(axis=1) >= 1e-6]
    r = np.where(heard, np.linalg.norm(p[:, None, :] - anchors[None], axis=-1) - dist, 0.0)
    a = np.abs(r)
    cost = np.where(heard, np.where(a <= delta, 0.5 * r**2, delta * (a - 0.5 * delta)), 0.0).sum(1)
    return p, cost


def multilaterate(ranges: np.ndarray, anchors: np.ndarray, scale: np.ndarray | None = None,
                  offset: np.ndarray | None = None, delta: float = 1.0, iters: int = 25,
                  z0: float = 0.0, passes: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Positions (T, 3) of one tag from ranges (T, A) (0 = none) to anchors (A, 3).

    A first pass starts every step at its heard anchors' centroid; later passes restart each step
    from the previous step's solution and keep whichever has the lower robust cost (this removes
    most mirror solutions of 3-anchor steps). Returns (positions, solved mask (T,)); unsolved
    steps are filled by the rule above."""
    T, A = ranges.shape
    scale = np.ones(A) if scale is None else np.asarray(scale, float)
    offset = np.zeros(A) if offset is None else np.asarray(offset, float)
    heard = ranges > 0
    n = heard.sum(1)
    dist = np.where(heard, (ranges - offset) / scale, 0.0)  # distances implied by the ranging model
    w0 = heard.astype(float)
    p = (w0 @ anchors) / np.maximum(w0.sum(1, keepdims=True), 1)
    p[:, 2] = z0
    full = n >= 4
    solved = n >= 3
    p, cost = _gauss_newton(p, heard, dist, anchors, delta, iters, full)
    for _ in range(passes - 1):
        prev = _hold(p, solved)
        start = np.vstack([prev[:1], prev[:-1]])
        q, qcost = _gauss_newton(start, heard, dist, anchors, delta, iters, full)
        better = qcost < cost - 1e-9
        p[better], cost[better] = q[better], qcost[better]
    out = _hold(p, solved, full)
    return out, solved


def _hold(p: np.ndarray, solved: np.ndarray, full: np.ndarray | None = None) -> np.ndarray:
    """Unsolved steps take the previous solved step's position (leading ones the first); with
    ``full``, 3-anchor steps take z from the previous solved step."""
    out = p.copy()
    last = None
    for t in range(len(p)):  # a loop over steps, cheap (T ~ 10^4)
        if solved[t]:
            if full is not None and not full[t] and last is not None:
                out[t, 2] = last[2]
            last = out[t].copy()
        elif last is not None:
            out[t] = last
    first = np.flatnonzero(solved)
    if len(first):
        out[: first[0]] = out[first[0]]
    return out


def interpolate_gaps(t: np.ndarray, p: np.ndarray, solved: np.ndarray) -> np.ndarray:
    """Positions (T, 3) with the unsolved steps replaced by linear interpolation in time between
    the solved steps around them (held before the first and after the last): a GO start that
    moves through a stretch of < 3 anchors instead of standing still at its entry."""
    idx = np.flatnonzero(solved)
    if len(idx) < 2:
        return p.copy()
    out = p.copy()
    for j in range(p.shape[1]):
        out[:, j] = np.interp(t, t[idx], p[idx, j])
    return out
