"""The constant-velocity filter of ``smooth`` (uloc.evaluation.smoothing)."""

from __future__ import annotations

import numpy as np
import pytest

from uloc.evaluation.smoothing import ConstantVelocityFilter, choose_ratio, filter_windows


def _rmse(a, b):
    return float(np.sqrt(((np.asarray(a) - np.asarray(b)) ** 2).sum(axis=1).mean()))


def test_the_filter_follows_a_straight_path_and_removes_jitter():
    t = np.arange(400) * 0.05
    path = np.c_[1.0 + 0.4 * t, -2.0 + 0.1 * t]  # constant velocity: the filter's own model
    exact = filter_windows(t, np.zeros(len(t)), path, ratio=5.0)
    assert np.abs(exact[200:] - path[200:]).max() < 1e-3  # no lag once the velocity is learned
    noisy = path + np.random.default_rng(0).normal(0, 0.03, path.shape)
    smoothed = filter_windows(t, np.zeros(len(t)), noisy, ratio=5.0)
    assert _rmse(smoothed[100:], path[100:]) < 0.5 * _rmse(noisy[100:], path[100:])
    # a large ratio follows the estimates, a small one smooths more
    loose = filter_windows(t, np.zeros(len(t)), noisy, ratio=1e6)
    assert _rmse(loose, noisy) < _rmse(smoothed, noisy)


def test_the_filter_restarts_after_a_gap_and_keeps_sequences_apart():
    f = ConstantVelocityFilter(ratio=1.0, gap=1.0)
    for k in range(20):
        f.push(0.1 * k, np.array([0.0]))
    assert f.push(2.0, np.array([0.5]))[0] < 0.5  # 0.1 s on: smoothed towards the past
    assert f.push(5.0, np.array([9.0]))[0] == 9.0  # 3 s on, > gap: a new start
    assert f.push(4.0, np.array([3.0]))[0] == 3.0  # time going back: a new start
    # two interleaved sequences, each in reverse order: the same as each alone, in time order
    rng = np.random.default_rng(1)
    t = np.arange(50) * 0.1
    a, b = rng.normal(size=(50, 2)), rng.normal(size=(50, 2))
    order = np.argsort(-t)
    z = np.r_[a[order], b[order]]
    out = filter_windows(np.r_[t[order], t[order]], np.r_[np.zeros(50), np.ones(50)], z, ratio=2.0)
    np.testing.assert_allclose(out[:50], filter_windows(t, np.zeros(50), a, 2.0)[order])
    np.testing.assert_allclose(out[50:], filter_windows(t, np.zeros(50), b, 2.0)[order])


def test_choose_ratio_picks_the_best_score_or_none():
    t = np.arange(300) * 0.05
    truth = np.c_[np.sin(t), np.cos(t)]
    noisy = truth + np.random.default_rng(2).normal(0, 0.05, truth.shape)
    seq = np.zeros(len(t))
    best, scores = choose_ratio(t, seq, noisy, truth, _rmse)
    assert best is not None and scores[best] == min(scores.values()) and scores[best] < scores[None]
    # estimates that are already exact: no ratio beats them
    best, scores = choose_ratio(t, seq, truth, truth, _rmse)
    assert best is None and scores[None] == 0.0


@pytest.mark.parametrize("ratio,gap", [(0.0, 1.0), (-1.0, 1.0), (float("nan"), 1.0), (1.0, 0.0)])
def test_bad_filter_parameters_are_refused(ratio, gap):
    with pytest.raises(ValueError, match="ratio|gap"):
        ConstantVelocityFilter(ratio, gap)
