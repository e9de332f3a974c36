"""GO's GTSAM back end (go.backend=gtsam) against the scipy one on one small problem."""

from __future__ import annotations

import numpy as np
import pytest

from test_baselines import ConstantPosition, few_anchor_stretch, rmse_mid, simulate
from uloc.baselines import gtsam_backend
from uloc.baselines.geometry import multilaterate
from uloc.baselines.go import GOConfig, GroundMap, graph_optimize
from uloc.errors import OptionError

pytestmark = pytest.mark.skipif(not gtsam_backend.available(), reason="gtsam not installed")


@pytest.mark.slow
def test_the_two_back_ends_give_the_same_estimates_within_a_centimetre():
    """Both tags over 240 steps, two windows (stitched), a stretch of 60 steps with two anchors
    heard, 10 % NLOS ranges: Huber ranges, lever, constant velocity and zero velocity per second,
    the height prior, the learned prior at the few-anchor steps, the outlier gate. Solved to
    convergence, the two back ends agree within 1 cm everywhere."""
    _, anchors, t, pos, ranges = simulate(rows=240, seed=1, nlos=0.1)
    few = few_anchor_stretch(ranges, 100, 160, np.argsort((ranges > 0).any(1).sum(0))[-2:])
    init = np.stack([multilaterate(few[:, k], anchors)[0] for k in range(2)], 1)
    learned = pos + np.random.default_rng(0).normal(0, 0.3, pos.shape)
    ground = GroundMap(pos.reshape(-1, 3))
    kw = dict(sigma_speed=0.5, outlier_gate=10.0, motion_dt="time", sigma_height=0.5, sigma_learned=0.2,
              learned_max_anchors=2, window=120, overlap=30, sigma_stitch=0.1, irls_iters=6, max_nfev=60)
    forms = {"scipy": dict(backend="scipy"), "gtsam": dict(backend="gtsam"),  # the ranges to fixed anchors
             "gtsam anchor keys": dict(backend="gtsam", gtsam_ranges="anchor_keys"),
             "gtsam ceres": dict(backend="gtsam", gtsam_damping="ceres")}  # GTSAM's Ceres-style damping
    out = {name: graph_optimize(t, few, anchors, init, cfg=GOConfig.plain(**form, **kw), ground=ground, learned=learned)
           for name, form in forms.items()}
    assert np.abs(out["scipy"] - out["gtsam"]).max() < 0.01
    assert np.abs(out["scipy"] - out["gtsam anchor keys"]).max() < 0.01
    assert np.abs(out["scipy"] - out["gtsam ceres"]).max() < 0.01
    assert rmse_mid(out["gtsam"], pos) < 0.6


def test_gtsam_back_end_refuses_what_it_cannot_do():
    _, anchors, t, pos, ranges = simulate(rows=40, seed=1)
    init = np.stack([multilaterate(ranges[:, k], anchors)[0] for k in range(2)], 1)
    with pytest.raises(ValueError, match="no GTSAM form"):
        graph_optimize(t, ranges, anchors, init, cfg=GOConfig.plain(backend="gtsam"),
                       priors=[(ConstantPosition, {})])
    with pytest.raises(OptionError, match=r"go.backend=ceres: choose scipy or gtsam"):
        graph_optimize(t, ranges, anchors, init, cfg=GOConfig.plain(backend="ceres"))
    with pytest.raises(OptionError, match=r"go.gtsam_damping=dogleg: choose gtsam or ceres"):
        graph_optimize(t, ranges, anchors, init, cfg=GOConfig.plain(backend="gtsam", gtsam_damping="dogleg"))


def test_a_round_that_would_repeat_the_last_one_is_skipped_exactly(monkeypatch):
    """A round whose kind (robust or gated) and start equal the last one's, which left its start
    as it was, is skipped: the estimates are bit-identical to solving every round, in fewer
    solves (the height prior's rounds and the gate's, each solved to the solver's last digit
    here, as the real drives' converge: docs/experiments.md)."""
    _, anchors, t, pos, ranges = simulate(rows=120, seed=2, nlos=0.1)
    init = np.stack([multilaterate(ranges[:, k], anchors)[0] for k in range(2)], 1)
    cfg = GOConfig.plain(backend="gtsam", sigma_speed=0.5, outlier_gate=10.0, sigma_height=0.5, irls_iters=6,
                         gate_iters=3, window=120, gtsam_tol=1e-14, max_nfev=200)
    ground = GroundMap(pos.reshape(-1, 3))
    solves = []
    real = gtsam_backend.gtsam.LevenbergMarquardtOptimizer

    def counted(*args):
        solves.append(1)
        return real(*args)

    monkeypatch.setattr(gtsam_backend.gtsam, "LevenbergMarquardtOptimizer", counted)
    skipping = graph_optimize(t, ranges, anchors, init, cfg=cfg, ground=ground)
    n_skipping, solves[:] = len(solves), []
    monkeypatch.setattr(gtsam_backend, "unchanged", lambda start, values: False)
    every = graph_optimize(t, ranges, anchors, init, cfg=cfg, ground=ground)
    assert len(solves) == 9 and n_skipping < 9
    np.testing.assert_array_equal(skipping, every)
