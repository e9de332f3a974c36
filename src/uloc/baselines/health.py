"""Anchor health, online: which anchor looks dead or biased, from the ranges and the estimates.

:class:`AnchorMonitor` is fed each row's (range-model corrected) ranges and the localizer's
estimate for it, causally, and keeps per anchor:

- a **bias estimate**: the median, over the last ``window_s`` seconds, of the anchor's
  leave-one-out residual — its range less the distance from the position that the *other*
  anchors heard at that row put the tag at (one Gauss–Newton step in x, y from the estimate,
  height kept). Leaving the anchor out matters: a biased anchor pulls the estimate towards its
  own reading, so its plain residual shows only part of its bias. Computed every ``every`` rows,
  at a tag hearing at least four anchors (three others, so the step is determined with one to
  spare). The anchor is flagged ``bias`` when ``|median| > bias_flag`` m over at least
  ``min_samples`` residuals. A biased anchor also skews the others' residuals (it is among their
  "others"), so each sampled row's most suspect anchor (largest leave-one-out residual) and every
  flagged anchor are left out of the others' positions (a second pass, with five or more anchors
  heard), and while one anchor is flagged a second needs twice the threshold: one bad anchor
  does not flag its neighbours.
- a **dead** clock: the seconds the tags spent, since the anchor was last heard, where the place
  model says training drives heard it (a (cell, anchor) pair of its table); flagged ``dead`` past
  ``dead_s`` seconds of that.

A median and thresholds rather than a filter: the residuals are heavy-tailed (multipath, NLOS
bursts), and a flag must not flicker with them. Detection only: online GO can subtract a
flagged anchor's bias (``go.online_bias_correction``, off: on the spatial hold-out it corrected a
healthy anchor). Swapped anchor IDs need the labels (``check-data`` proposes a permutation); this
monitor has no rule for them (they would show, if at all, as biased anchors; not tested).
"""

from __future__ import annotations

from collections import deque

import numpy as np


class AnchorMonitor:
    def __init__(self, anchors: np.ndarray, place=None, window_s: float = 30.0, every: int = 10,
                 bias_flag: float = 0.5, min_samples: int = 40, dead_s: float = 20.0):
        self.anchors = np.asarray(anchors, float)
        self.place = place
        self.window_s, self.every = float(window_s), int(every)
        self.bias_flag, self.min_samples, self.dead_s = float(bias_flag), int(min_samples), float(dead_s)
        self.reset()

    def reset(self) -> None:
        A = len(self.anchors)
        self.residuals: list[deque] = [deque() for _ in range(A)]  # (t, residual)
        self.unheard_s = np.zeros(A)  # expected-but-unheard seconds since last heard
        self.rows = 0
        self.last_t: float | None = None
        self.suspects: set[int] = set()  # anchors flagged biased: left out of the others' positions
        self._bias = np.full(A, np.nan)  # the bias estimates, recomputed when residuals come in
        self._biased: dict[int, str] = {}

    def _leave_one_out(self, p: np.ndarray, ranges: np.ndarray) -> dict[int, float]:
        """Per heard anchor of one tag, its residual against the others' position (see the module
        doc): each anchor's Gauss-Newton step solved from the 2 x 2 normal equations less its own
        row, all anchors at once."""
        heard = np.flatnonzero(ranges > 0)
        if len(heard) < 4 or not np.isfinite(p).all():
            return {}
        diff = p - self.anchors[heard]
        dist = np.maximum(np.linalg.norm(diff, axis=1), 1e-6)
        jac = diff[:, :2] / dist[:, None]  # d distance / d (x, y)
        res = ranges[heard] - dist
        outer = jac[:, :, None] * jac[:, None, :]  # (n, 2, 2)
        rhs = jac * res[:, None]

        def residuals(drop: np.ndarray) -> np.ndarray:
            """Each anchor's residual from the others less ``drop`` (all others where < 3 remain)."""
            keep = ~drop
            n_other = keep.sum() - keep  # the others kept, per anchor
            use = np.where((n_other >= 3)[:, None], keep[None, :], True) & ~np.eye(len(heard), dtype=bool)
            normal = np.einsum("ij,jkl->ikl", use.astype(float), outer)
            grad = use.astype(float) @ rhs
            det = normal[:, 0, 0] * normal[:, 1, 1] - normal[:, 0, 1] * normal[:, 1, 0]
            det = np.where(np.abs(det) > 1e-9, det, np.nan)  # collinear others: no residual
            step = np.stack([normal[:, 1, 1] * grad[:, 0] - normal[:, 0, 1] * grad[:, 1],
                             normal[:, 0, 0] * grad[:, 1] - normal[:, 1, 0] * grad[:, 0]], 1) / det[:, None]
            q = np.repeat(p[None], len(heard), 0)
            q[:, :2] += step
            return ranges[heard] - np.linalg.norm(q - self.anchors[heard], axis=1)

        trusted = np.array([a not in self.suspects for a in heard])
        first = residuals(~trusted)
        out = first
        if len(heard) >= 5 and np.isfinite(first).any():
            worst = int(np.nanargmax(np.abs(first)))  # this row's most suspect anchor: out of the others' positions
            drop = ~trusted
            drop[worst] = True
            out = residuals(drop)
            out[worst] = first[worst]
        return {int(a): float(r) for a, r in zip(heard, out, strict=True) if np.isfinite(r)}

    def update(self, t: float, ranges: np.ndarray, est: np.ndarray) -> None:
        """One row: ``ranges`` (tags, A), 0 = not heard; ``est`` (tags, 3) in the anchors' frame."""
        dt = 0.0 if self.last_t is None else max(float(t) - self.last_t, 0.0)
        self.last_t = float(t)
        heard = (ranges > 0).any(axis=0)
        expected = ~heard & (self.place.heard_from(est, len(self.anchors)) if self.place is not None
                             else np.zeros(len(self.anchors), bool))
        self.unheard_s[heard] = 0.0
        self.unheard_s[expected] += dt
        self.rows += 1
        if self.rows % self.every:
            return
        for k in range(len(ranges)):  # every ``every`` rows: the residuals, the window, the estimates
            for a, r in self._leave_one_out(np.asarray(est[k], float), ranges[k]).items():
                self.residuals[a].append((float(t), r))
        for q in self.residuals:
            while q and q[0][0] < float(t) - self.window_s:
                q.popleft()
        self._bias = np.array([np.median([r for _, r in q]) if len(q) >= self.min_samples else np.nan
                               for q in self.residuals])
        self._biased, count = {}, 0
        for a in np.argsort(-np.nan_to_num(np.abs(self._bias), nan=-1.0)):
            b = self._bias[a]
            if np.isfinite(b) and abs(b) > self.bias_flag * (2 if count else 1):
                self._biased[int(a)] = f"bias{b:+.2f}"
                count += 1
        self.suspects = set(self._biased)

    def bias(self) -> np.ndarray:
        """(A,) each anchor's bias estimate (m; NaN with fewer than ``min_samples`` residuals)."""
        return self._bias.copy()

    def flags(self) -> dict[int, str]:
        """Anchor -> ``dead`` or ``bias+0.98`` for every anchor that looks so now."""
        out = {int(a): "dead" for a in np.flatnonzero(self.unheard_s >= self.dead_s)}
        return {**{a: v for a, v in self._biased.items() if a not in out}, **out}

    @staticmethod
    def describe(flags: dict[int, str]) -> str:
        """``3:bias+0.98;7:dead`` ('' when every anchor looks well)."""
        return ";".join(f"{a}:{v}" for a, v in sorted(flags.items()))


def drive_biases(anchors: np.ndarray, t: np.ndarray, ranges: np.ndarray, est: np.ndarray, flag: float,
                 every: int = 10, min_samples: int = 40) -> tuple[np.ndarray, dict[int, float]]:
    """Each anchor's range bias over a whole drive, from a solution ``est`` (T, tags, 3) of its
    ``ranges`` (T, tags, A; in metres, 0 = not heard): an :class:`AnchorMonitor` fed every row
    with its window the whole drive, so each estimate is the median of the anchor's leave-one-out
    residuals over every ``every``-th row (with the monitor's rules: a flagged anchor out of the
    others' positions, a second flag at twice ``flag``). Returns the estimates (A,) m (NaN with
    fewer than ``min_samples`` residuals) and the flagged anchors with their bias."""
    monitor = AnchorMonitor(anchors, window_s=np.inf, every=every, bias_flag=flag, min_samples=min_samples)
    for i in range(len(t)):
        monitor.update(t[i], ranges[i], est[i])
    bias = monitor.bias()
    return bias, {int(a): float(bias[a]) for a in sorted(monitor.suspects)}
