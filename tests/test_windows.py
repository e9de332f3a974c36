from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uloc.data.windows import anchors_heard, gather_windows, make_windows


def loop_windows(t, ranges, seq_len, min_anchors, bin_s=0.05):
    """The plain-loop statement of the rules, written independently of the vectorized code."""
    kept = []
    for i in range(len(t) - seq_len + 1):
        if t[i + seq_len - 1] - t[i] >= 2 * seq_len * bin_s:
            continue
        best = 0
        for j in range(i, i + seq_len):
            heard = 0
            for a in range(ranges.shape[2]):
                if any(ranges[j, k, a] > 0 for k in range(ranges.shape[1])):
                    heard += 1
            best = max(best, heard)
        if best >= min_anchors:
            kept.append(i)
    return kept


def random_sequence(rng, n, n_tags=2, n_anchors=10):
    steps = rng.choice([0.05, 0.1, 0.05, 0.05, 1.5, 0.05], size=n)  # some gaps, some big
    t = 1000 + np.cumsum(steps)
    ranges = np.where(rng.random((n, n_tags, n_anchors)) < 0.1, rng.uniform(1, 300, (n, n_tags, n_anchors)), 0.0)
    ranges[rng.random(n) < 0.4] = 0.0  # silent bins
    return t, ranges


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("seq_len,min_anchors", [(20, 1), (5, 2), (1, 1), (7, 0), (20, 3)])
def test_windows_match_plain_loop(seed, seq_len, min_anchors):
    rng = np.random.default_rng(seed)
    t, ranges = random_sequence(rng, 300)
    got = make_windows(t, anchors_heard(ranges), seq_len, min_anchors)
    assert got.tolist() == loop_windows(t, ranges, seq_len, min_anchors)


def test_gap_rule_boundary():
    # a window spanning exactly 2*S*50 ms is dropped, one just under is kept
    seq_len = 4
    t = np.array([0.0, 0.05, 0.1, 0.4, 0.44])  # window 0 spans 0.4 = 2*4*0.05: dropped; 1 spans 0.39
    heard = np.ones(5, dtype=int)
    assert make_windows(t, heard, seq_len, 1).tolist() == [1]


def test_short_sequence_has_no_windows():
    assert make_windows(np.arange(3) * 0.05, np.ones(3, int), 20).size == 0


def test_gather_windows():
    values = np.arange(10)[:, None] * np.ones((1, 2))
    w = gather_windows(values, np.array([0, 3]), 4)
    assert w.shape == (2, 4, 2) and w[1, :, 0].tolist() == [3, 4, 5, 6]


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(0, 60),
    seq_len=st.integers(1, 25),
    min_anchors=st.integers(0, 4),
    seed=st.integers(0, 10_000),
)
def test_windows_property(n, seq_len, min_anchors, seed):
    rng = np.random.default_rng(seed)
    t, ranges = random_sequence(rng, n, n_tags=1, n_anchors=4)
    got = make_windows(t, anchors_heard(ranges), seq_len, min_anchors)
    assert got.tolist() == loop_windows(t, ranges, seq_len, min_anchors)
