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
bursts), and a flag must not flicker with them. Detection only; what a flag does to the estimate
is the estimator's business. Swapped anchor IDs need the labels (``check-data`` proposes a
permutation); they show here as two biased anchors.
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

    def _expected(self, est: np.ndarray) -> np.ndarray:
        """(A,) whether a training drive heard each anchor from a tag's current cell."""
        out = np.zeros(len(self.anchors), bool)
        if self.place is None:
            return out
        table = self.place.__dict__.get("_table")
        if table is None:
            table = self.place.__dict__["_table"] = {key: float(v) for key, v in self.place.spread.items()}
        for p in est:
            if np.isfinite(p[:2]).all():
                ix, iy = (int(np.floor(v / self.place.cell)) for v in p[:2])
                for a in range(len(self.anchors)):
                    if not out[a] and (ix, iy, a) in table:
                        out[a] = True
        return out

    def _leave_one_out(self, p: np.ndarray, ranges: np.ndarray) -> dict[int, float]:
        """Per heard anchor of one tag, its residual against the others' position (see the module doc)."""
        heard = np.flatnonzero(ranges > 0)
        out = {}
        if len(heard) < 4 or not np.isfinite(p).all():
            return out
        diff = p - self.anchors[heard]
        dist = np.maximum(np.linalg.norm(diff, axis=1), 1e-6)
        jac = diff[:, :2] / dist[:, None]  # d distance / d (x, y)
        res = ranges[heard] - dist
        trusted = np.array([a not in self.suspects for a in heard])

        def residual(i: int, drop: np.ndarray) -> float:
            keep = (np.arange(len(heard)) != i) & ~drop
            if keep.sum() < 3:
                keep = np.arange(len(heard)) != i
            step, *_ = np.linalg.lstsq(jac[keep], res[keep], rcond=None)
            q = p.copy()
            q[:2] += step
            return float(ranges[heard[i]] - np.linalg.norm(q - self.anchors[heard[i]]))

        first = np.array([residual(i, ~trusted) for i in range(len(heard))])
        worst = int(np.argmax(np.abs(first)))  # this row's most suspect anchor: out of the others' positions
        drop = ~trusted | (np.arange(len(heard)) == worst)
        for i, a in enumerate(heard):
            out[int(a)] = first[i] if i == worst or len(heard) < 5 else residual(i, drop)
        return out

    def update(self, t: float, ranges: np.ndarray, est: np.ndarray) -> None:
        """One row: ``ranges`` (tags, A), 0 = not heard; ``est`` (tags, 3) in the anchors' frame."""
        dt = 0.0 if self.last_t is None else max(float(t) - self.last_t, 0.0)
        self.last_t = float(t)
        heard = (ranges > 0).any(axis=0)
        expected = self._expected(est) & ~heard
        self.unheard_s[heard] = 0.0
        self.unheard_s[expected] += dt
        self.rows += 1
        if self.rows % self.every == 0:
            for k in range(len(ranges)):
                for a, r in self._leave_one_out(np.asarray(est[k], float), ranges[k]).items():
                    self.residuals[a].append((float(t), r))
        for q in self.residuals:
            while q and q[0][0] < float(t) - self.window_s:
                q.popleft()

    def bias(self) -> np.ndarray:
        """(A,) each anchor's bias estimate (m; NaN with fewer than ``min_samples`` residuals)."""
        return np.array([np.median([r for _, r in q]) if len(q) >= self.min_samples else np.nan
                         for q in self.residuals])

    def flags(self) -> dict[int, str]:
        """Anchor -> ``dead`` or ``bias+0.98`` for every anchor that looks so now."""
        out = {int(a): "dead" for a in np.flatnonzero(self.unheard_s >= self.dead_s)}
        bias = self.bias()
        biased = 0
        for a in np.argsort(-np.nan_to_num(np.abs(bias), nan=-1.0)):
            b = bias[a]
            if not np.isfinite(b) or abs(b) <= self.bias_flag * (2 if biased else 1):
                continue
            if int(a) not in out:
                out[int(a)] = f"bias{b:+.2f}"
                biased += 1
        self.suspects = {a for a, v in out.items() if v.startswith("bias")}
        return out

    @staticmethod
    def describe(flags: dict[int, str]) -> str:
        """``3:bias+0.98;7:dead`` ('' when every anchor looks well)."""
        return ";".join(f"{a}:{v}" for a, v in sorted(flags.items()))
