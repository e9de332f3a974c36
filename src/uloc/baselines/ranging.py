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

``PlaceModel`` (``ranging.place_cell``) refines the power table's sigmas by where the tag is:
per cell of the site and anchor, the training ranges' own spread (see its docstring). As the
place of a test range is not known, the ``baseline`` task solves twice: once with the power
table's sigmas, then with each range's place sigma at the first solution's position.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd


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


def _errors(positions, ranges, anchors, scale=None, offset=None) -> np.ndarray:
    """(R, tags, A): range - (scale * |p - anchor| + offset), scale and offset 1 and 0 by default
    (what GO's range factors predict); meaningless where a range is not heard."""
    A = anchors.shape[0]
    scale = np.ones(A) if scale is None else np.asarray(scale, float)
    offset = np.zeros(A) if offset is None else np.asarray(offset, float)
    dist = np.linalg.norm(positions[:, :, None, :] - anchors[None, None], axis=-1)
    return ranges - (scale * dist + offset)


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
    heard = ranges > 0
    if not heard.any():
        raise ValueError("no training ranges to fit the range model on")
    err = _errors(positions, ranges, anchors, scale, offset)[heard]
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


@dataclass
class PlaceModel:
    """Each anchor's range spread by place: per cell of ``cell`` m (x, y in the anchors' frame)
    and anchor, the ``quantile`` of the training ranges' |error| heard from that cell (less the
    power table's bias), where at least ``min_count`` were. Multipath is a property of where the
    tag is as much as of the signal: on MCD one anchor reads tens of metres long on a road for
    most of a drive while other anchors heard there with as weak a first path read true. The
    power table cannot tell the two apart (its weak bins are a mixture of both and get the
    mixture's spread); a cell's own training ranges can. A table and not a smooth field for the
    reasons of ``RangeModel``; cells with too few ranges, and every place the training drives
    did not pass, keep the power table's sigma."""

    cell: float
    spread: pd.Series  # m, indexed by (ix, iy, anchor); only the cells with >= min_count ranges
    ref_spread: float  # m, the power model's typical spread: sigmas are relative to it

    def relative_sigma(self, positions: np.ndarray, ranges: np.ndarray) -> np.ndarray:
        """(T, tags, A): each heard range's spread from where its tag is (positions (T, tags, 3))
        relative to a typical range's, never below 1; NaN where the cell has no value or the
        range is not heard."""
        t, k, a = np.nonzero(ranges > 0)
        ij = np.floor(positions[t, k, :2] / self.cell)
        ok = np.isfinite(ij).all(axis=1)  # a NaN position (none solved) finds no cell
        t, k, a, ij = t[ok], k[ok], a[ok], ij[ok].astype(np.int64)
        found = self.spread.reindex(pd.MultiIndex.from_arrays([ij[:, 0], ij[:, 1], a])).to_numpy()
        out = np.full(ranges.shape, np.nan)
        out[t, k, a] = np.maximum(found / self.ref_spread, 1.0)  # NaN (no value) stays NaN
        return out

    def row_sigma(self, positions: np.ndarray, ranges: np.ndarray) -> np.ndarray:
        """:meth:`relative_sigma` of one row (positions (tags, 3), ranges (tags, A)) by a dict
        lookup (a pandas reindex per row costs ~1 ms; the online localizer calls this per row)."""
        table = self.__dict__.get("_table")
        if table is None:
            table = self.__dict__["_table"] = {key: float(v) for key, v in self.spread.items()}
        out = np.full(ranges.shape, np.nan)
        for k, a in zip(*np.nonzero(ranges > 0), strict=True):
            xy = positions[k, :2]
            if np.isfinite(xy).all():
                v = table.get((int(np.floor(xy[0] / self.cell)), int(np.floor(xy[1] / self.cell)), int(a)))
                if v is not None:
                    out[k, a] = max(v / self.ref_spread, 1.0)
        return out

    def heard_from(self, positions: np.ndarray, n_anchors: int) -> np.ndarray:
        """(n_anchors,) whether training ranges of each anchor were heard from the cell of any of
        ``positions`` (tags, 3): the anchors the table has a value for there."""
        cells = self.__dict__.get("_cells")
        if cells is None:  # (ix, iy) -> the anchors with a value, built once
            cells = self.__dict__["_cells"] = {}
            for ix, iy, a in self.spread.index:
                cells.setdefault((int(ix), int(iy)), set()).add(int(a))
        out = np.zeros(n_anchors, bool)
        for p in positions:
            if np.isfinite(p[:2]).all():
                out[list(cells.get((int(np.floor(p[0] / self.cell)), int(np.floor(p[1] / self.cell))), ()))] = True
        return out

    def cells(self) -> int:
        """The (cell, anchor) pairs with a value."""
        return len(self.spread)


def fit_place_model(positions: np.ndarray, ranges: np.ndarray, power: np.ndarray, anchors: np.ndarray,
                    model: RangeModel, scale: np.ndarray | None = None, offset: np.ndarray | None = None,
                    cell: float = 10.0, min_count: int = 20, quantile: float = 0.95) -> PlaceModel:
    """positions (R, tags, 3) labelled tag positions in the anchors' frame, ranges (R, tags, A)
    with 0 = none, power (R, tags, A, 2); ``model``: the power range model, whose bias is taken off
    each range first (as GO sees it) and whose typical spread the sigmas are relative to. A cell's
    spread is the quantile of the corrected ranges' |error| there: an anchor that reads long by
    the same +40 m all over a cell gets a spread of 40 m, not of its scatter around +40."""
    if not cell > 0:
        raise ValueError(f"the place cell must be > 0 m, got {cell}")
    if not 0.0 < quantile < 1.0:
        raise ValueError(f"quantile must be in (0, 1), got {quantile}")
    t, k, a = np.nonzero(ranges > 0)
    err = _errors(positions, ranges, anchors, scale, offset)[t, k, a] - model.bias_of(power[t, k, a])
    xy = positions[t, k, :2]
    ok = np.isfinite(err) & np.isfinite(xy).all(axis=1)
    ij = np.floor(xy[ok] / cell).astype(np.int64)
    df = pd.DataFrame({"ix": ij[:, 0], "iy": ij[:, 1], "a": a[ok], "dev": np.abs(err[ok])})
    stats = df.groupby(["ix", "iy", "a"])["dev"].agg(n="size", spread=lambda d: d.quantile(quantile))
    return PlaceModel(float(cell), stats.loc[stats["n"] >= min_count, "spread"], model.ref_spread)
