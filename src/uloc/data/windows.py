"""Vectorized windowing: which window start indices of a sequence are kept.

Rules (the method page, as in the paper's public code): windows of ``seq_len`` consecutive
bins with stride 1; a window is dropped when its time span ``t[i+S-1] - t[i]`` is at least
``2 * S * bin_s`` (a big gap inside it), and kept only when at some step at least
``min_anchors`` distinct anchors are heard (by any tag).
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from uloc.errors import ULocError


def anchors_heard(ranges: np.ndarray) -> np.ndarray:
    """Number of distinct anchors heard by any tag per bin. ranges: (T, n_tags, n_anchors)."""
    return (ranges > 0).any(axis=1).sum(axis=1)  # (T,)


def make_windows(
    t: np.ndarray,
    heard: np.ndarray,
    seq_len: int,
    min_anchors: int = 1,
    bin_s: float = 0.05,
) -> np.ndarray:
    """Start indices (int64, increasing) of the kept windows of one sequence.

    ``t``: (T,) bin times in seconds; ``heard``: (T,) anchors heard per bin.
    """
    if seq_len < 1:
        raise ULocError(f"data.seq_len must be >= 1, got {seq_len}")
    t = np.asarray(t, dtype=np.float64)
    heard = np.asarray(heard)
    if t.shape != heard.shape or t.ndim != 1:
        raise ULocError(f"make_windows: t {t.shape} and heard {heard.shape} must be equal 1-D shapes")
    n = len(t) - seq_len + 1
    if n <= 0:
        return np.zeros(0, dtype=np.int64)
    span = t[seq_len - 1 :] - t[:n]  # (n,)
    best = sliding_window_view(heard, seq_len).max(axis=1)  # (n,)
    return np.flatnonzero(window_kept(span, best, seq_len, min_anchors, bin_s)).astype(np.int64)


def window_kept(span, most, seq_len: int, min_anchors: int = 1, bin_s: float = 0.05):
    """Whether a window is kept (the module's rules), elementwise: ``span`` its time span
    ``t[last] - t[first]`` (s), ``most`` the most anchors heard at one of its steps. One rule for
    the data modules' windows and for a stream's (:mod:`uloc.tasks.localizer`)."""
    ok = np.asarray(span) < 2 * seq_len * bin_s
    return ok & (np.asarray(most) >= min_anchors) if min_anchors > 0 else ok


def gather_windows(values: np.ndarray, starts: np.ndarray, seq_len: int) -> np.ndarray:
    """values (T, ...) -> windows (N, S, ...) for the given start indices."""
    idx = starts[:, None] + np.arange(seq_len)[None, :]  # (N, S)
    return values[idx]
