"""A causal constant-velocity Kalman filter over a model's window estimates.

A sequence model's estimate for each window is made from that window alone, so successive
estimates jitter around the path even where the path is smooth. A constant-velocity Kalman
filter (white acceleration noise; Bar-Shalom et al., *Estimation with Applications to
Tracking*, §6.2) over the windows' estimates, in time order, removes part of that jitter.
It is causal (an estimate uses only the windows up to it), so it serves a live stream as well.

Each coordinate is filtered on its own with the same model, so one 2×2 covariance serves all
coordinates (it does not depend on the measurements). The model has one free parameter, the
ratio ``q / r`` of the acceleration noise density (m²/s³) to the estimates' noise variance
(m²), in 1/s³: large follows the estimates closely, small smooths more. scipy and
filterpy-like libraries would need a loop over coordinates and restarts around gaps; the
class below is the whole filter.
"""

from __future__ import annotations

import numpy as np

#: ratios searched on the validation split (1/s³), a quarter decade apart
RATIO_GRID = tuple(float(r) for r in np.logspace(-2, 6, 33))


class ConstantVelocityFilter:
    """Feed estimates one at a time with :meth:`push` (time in s, any number of coordinates);
    returns the filtered estimate. The filter restarts after a gap longer than ``gap`` seconds
    (or a time that goes backwards) and at :meth:`reset`."""

    def __init__(self, ratio: float, gap: float = 1.0):
        if not (np.isfinite(ratio) and ratio > 0):
            raise ValueError(f"ratio must be a positive number (1/s³), got {ratio}")
        if not gap > 0:
            raise ValueError(f"gap must be positive (s), got {gap}")
        self.ratio, self.gap = float(ratio), float(gap)
        self.reset()

    def reset(self) -> None:
        self._t = None
        self._pos = self._vel = None

    def push(self, t: float, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=np.float64)
        dt = None if self._t is None else t - self._t
        if dt is None or dt <= 0 or dt > self.gap:
            # start: the position is the estimate (variance r = 1, the unit), the velocity unknown
            self._t, self._pos, self._vel = t, z.copy(), np.zeros_like(z)
            self._p = [1.0, 0.0, 1e6]  # P00, P01, P11 in units of r
            return self._pos.copy()
        p00, p01, p11 = self._p
        q = self.ratio
        # predict: x <- F x, P <- F P F' + Q with F = [[1, dt], [0, 1]], Q = q [[dt³/3, dt²/2], [dt²/2, dt]]
        self._pos = self._pos + dt * self._vel
        p00, p01, p11 = (p00 + 2 * dt * p01 + dt * dt * p11 + q * dt**3 / 3,
                         p01 + dt * p11 + q * dt**2 / 2, p11 + q * dt)
        # update with the estimate (H = [1, 0], R = 1)
        s = p00 + 1.0
        k0, k1 = p00 / s, p01 / s
        innovation = z - self._pos
        self._pos = self._pos + k0 * innovation
        self._vel = self._vel + k1 * innovation
        self._p = [(1 - k0) * p00, (1 - k0) * p01, p11 - k1 * p01]
        self._t = t
        return self._pos.copy()


def filter_windows(t: np.ndarray, seq: np.ndarray, z: np.ndarray, ratio: float, gap: float = 1.0) -> np.ndarray:
    """Filter the window estimates ``z`` (N, D) of possibly several sequences: each sequence
    (``seq`` ids, (N,)) on its own, in the order of ``t`` (N,) within it; the result in the
    input's order."""
    t, seq, z = np.asarray(t, np.float64), np.asarray(seq), np.asarray(z, np.float64)
    out = np.empty_like(z)
    for s in np.unique(seq):
        idx = np.flatnonzero(seq == s)
        idx = idx[np.argsort(t[idx], kind="stable")]
        f = ConstantVelocityFilter(ratio, gap)
        for i in idx:
            out[i] = f.push(float(t[i]), z[i])
    return out


def choose_ratio(t, seq, z, target, score, grid=RATIO_GRID, gap: float = 1.0) -> tuple[float | None, dict]:
    """The ratio of ``grid`` with the lowest ``score(filtered, target)`` on these windows (the
    validation split), or None when none beats the unfiltered estimates; and every score
    (key None: unfiltered)."""
    scores = {None: float(score(np.asarray(z, np.float64), target))}
    for ratio in grid:
        scores[ratio] = float(score(filter_windows(t, seq, z, ratio, gap), target))
    best = min(scores, key=lambda r: scores[r])
    return best, scores
