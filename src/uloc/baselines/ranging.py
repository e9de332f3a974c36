"""A range-error model from the UWB power readings, fitted on labelled training data.

Each range comes with the first-path power (fps) and the total received power (rss), in dBm. A
weak first path and a large gap between the total and the first-path power are the usual signs of
a non-line-of-sight range. The model is a table over (fps, rss - fps) bins of the training
ranges' errors against the labelled positions: per bin the median error (a bias, subtracted from
the ranges) and a quantile of the absolute deviation from it (a spread). In GO a range's sigma is
``GOConfig.sigma_range`` (the ``baseline`` task sets it to ``ranging.sigma_typical``) times its
bin's spread relative to the spread of the bin with the most training ranges, so that sigma stays
a typical range's and a multipath-prone bin's ranges get proportionally less weight. On MCD's
seven training sequences (quantile 0.95) the most populated bin (fps >= -85 dBm, rss - fps < 4 dB)
reads 0.17 m long with a spread of 0.60 m, the bins with fps < -100 dBm 0.7-1.7 m long with
spreads of 26-139 m (docs/experiments.md, Idea 5).

A lookup table and not a regression or a learned layer: the error distributions are skewed and
heavy-tailed (a mixture of line-of-sight and multipath), and a median and a quantile per bin
describe them without assuming a shape; two inputs leave the table small (40 bins) and every
bin's count and values are printed with the run. Bins with fewer than ``min_count`` training
ranges take their fps row's values, or else the global ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class RangeModel:
    fps_edges: np.ndarray  # (F - 1,) dBm, inner bin edges
    gap_edges: np.ndarray  # (G - 1,) dB
    bias: np.ndarray  # (F, G) m, the median of (range - true distance)
    spread: np.ndarray  # (F, G) m, that quantile of |error - bias|
    count: np.ndarray  # (F, G) training ranges per bin
    global_bias: float  # over all training ranges: the values of empty bins and unreadable power
    global_spread: float
    ref_spread: float  # the spread of the bin with the most training ranges

    def _lookup(self, table: np.ndarray, default: float, power: np.ndarray) -> np.ndarray:
        """table's value in each reading's bin; ``default`` where a reading is not finite."""
        fps, rss = power[..., 0], power[..., 1]
        i, j = np.digitize(fps, self.fps_edges), np.digitize(rss - fps, self.gap_edges)
        ok = np.isfinite(fps) & np.isfinite(rss)
        return np.where(ok, table[i, j], default)  # digitize puts NaN in the last bin; replaced here

    def bias_of(self, power: np.ndarray) -> np.ndarray:
        """Per-range bias (m) for power (..., 2): (first-path, total) dBm."""
        return self._lookup(self.bias, self.global_bias, power)

    def relative_sigma(self, power: np.ndarray) -> np.ndarray:
        """Per-range spread relative to the most populated bin's (1 = a typical range)."""
        return self._lookup(self.spread, self.global_spread, power) / self.ref_spread

    def apply(self, ranges: np.ndarray, power: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ranges less their bins' bias, each range's sigma relative to a typical range's) for
        ranges (..., A) with 0 = none and their power (..., A, 2); a corrected range stays > 0
        (heard), and unheard cells get sigma 1."""
        heard = ranges > 0
        corrected = np.where(heard, np.maximum(ranges - self.bias_of(power), 1e-3), 0.0)
        return corrected, np.where(heard, self.relative_sigma(power), 1.0)

    def table(self) -> str:
        """The fitted table, one line per fps bin: bias / spread (count) per gap bin."""
        def label(edges, k, unit):
            lo = "-inf" if k == 0 else f"{edges[k - 1]:g}"
            hi = "inf" if k == len(edges) else f"{edges[k]:g}"
            return f"[{lo}, {hi}) {unit}"

        head = "fps \\ rss-fps: " + " | ".join(label(self.gap_edges, j, "dB") for j in range(len(self.gap_edges) + 1))
        lines = [head]
        for i in range(len(self.fps_edges) + 1):
            cells = [f"{self.bias[i, j]:.2f}/{self.spread[i, j]:.2f} ({self.count[i, j]})"
                     for j in range(len(self.gap_edges) + 1)]
            lines.append(f"{label(self.fps_edges, i, 'dBm')}: " + " | ".join(cells))
        return "\n".join(lines)


def fit_range_model(positions: np.ndarray, ranges: np.ndarray, power: np.ndarray, anchors: np.ndarray,
                    scale: np.ndarray | None = None, offset: np.ndarray | None = None,
                    fps_edges=(-100.0, -95.0, -90.0, -85.0), gap_edges=(4.0, 6.0, 8.0, 10.0, 12.0, 15.0, 20.0),
                    min_count: int = 100, quantile: float = 0.95) -> RangeModel:
    """positions (R, tags, 3) labelled tag positions in the anchors' frame; ranges (R, tags, A),
    0 = none; power (R, tags, A, 2) dBm; the errors are taken against the ranging model
    ``scale * |p - anchor| + offset`` (defaults 1, 0), i.e. what GO's range factors predict."""
    if not 0.0 < quantile < 1.0:
        raise ValueError(f"quantile must be in (0, 1), got {quantile}")
    fps_edges, gap_edges = np.asarray(fps_edges, float), np.asarray(gap_edges, float)
    if np.any(np.diff(fps_edges) <= 0) or np.any(np.diff(gap_edges) <= 0):
        raise ValueError("the power bin edges must increase")
    A = anchors.shape[0]
    scale = np.ones(A) if scale is None else np.asarray(scale, float)
    offset = np.zeros(A) if offset is None else np.asarray(offset, float)
    heard = ranges > 0
    if not heard.any():
        raise ValueError("no training ranges to fit the range model on")
    dist = np.linalg.norm(positions[:, :, None, :] - anchors[None, None], axis=-1)
    err = (ranges - (scale * dist + offset))[heard]
    pw = power[heard]
    ok = np.isfinite(err) & np.isfinite(pw).all(axis=-1)
    err, pw = err[ok], pw[ok]
    if len(err) < min_count:
        raise ValueError(f"{len(err)} training ranges with power readings, fewer than min_count={min_count}")
    gb = float(np.median(err))
    gs = float(np.quantile(np.abs(err - gb), quantile))
    F, G = len(fps_edges) + 1, len(gap_edges) + 1
    i = np.digitize(pw[:, 0], fps_edges)
    j = np.digitize(pw[:, 1] - pw[:, 0], gap_edges)
    bias, spread, count = np.full((F, G), gb), np.full((F, G), gs), np.zeros((F, G), int)
    for a in range(F):
        row = i == a
        if row.sum() >= min_count:  # the fallback of this row's sparse bins
            rb = float(np.median(err[row]))
            bias[a], spread[a] = rb, float(np.quantile(np.abs(err[row] - rb), quantile))
        for b in range(G):
            q = row & (j == b)
            count[a, b] = int(q.sum())
            if count[a, b] >= min_count:
                bias[a, b] = float(np.median(err[q]))
                spread[a, b] = float(np.quantile(np.abs(err[q] - bias[a, b]), quantile))
    spread = np.maximum(spread, 1e-3)
    ref = float(spread.flat[int(np.argmax(count))])
    return RangeModel(fps_edges, gap_edges, bias, spread, count, gb, max(gs, 1e-3), ref)
