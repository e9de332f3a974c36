"""GO online (go.mode=online): causal, recovers after an outage and after a wrong start."""

from __future__ import annotations

import numpy as np
import pytest

from test_baselines import rmse_mid, simulate
from uloc.baselines import gtsam_backend
from uloc.baselines.go import GOConfig, GOProblem
from uloc.baselines.online import OnlineGO, solve_online

pytestmark = pytest.mark.skipif(not gtsam_backend.available(), reason="gtsam not installed")
CFG = GOConfig.plain(sigma_speed=0.5, outlier_gate=10.0, motion_dt="time", mode="online")


def test_an_online_estimate_does_not_depend_on_later_rows():
    _, anchors, t, pos, ranges = simulate(rows=300, seed=3)
    first = solve_online(GOProblem(t, ranges, anchors), CFG)
    later = ranges.copy()
    later[150:] = np.where(later[150:] > 0, later[150:] + np.random.default_rng(0).uniform(0, 30, later[150:].shape), 0)
    second = solve_online(GOProblem(t, later, anchors), CFG)
    np.testing.assert_array_equal(first[:150], second[:150])
    assert np.abs(first[150:] - second[150:]).max() > 0.1  # (and the later rows did change)
    assert rmse_mid(first, pos) < 0.5


def test_online_recovers_after_a_ten_second_outage():
    """No range for 200 rows (10 s at 50 ms): the track coasts on the motion priors, then the
    returning anchors bring it back within 0.5 m in 5 s."""
    _, anchors, t, pos, ranges = simulate(rows=900, seed=4)
    out = ranges.copy()
    out[300:500] = 0.0
    est = solve_online(GOProblem(t, out, anchors), CFG)
    assert rmse_mid(est[:300], pos[:300]) < 0.5
    assert rmse_mid(est[600:], pos[600:]) < 0.5
    assert np.isfinite(est).all()


def test_online_recovers_after_a_wrong_start():
    """The first 2 s: one anchor heard and a learner 40 m off (the only start there is); once
    the anchors return the geometry takes the track back."""
    _, anchors, t, pos, ranges = simulate(rows=600, seed=5)
    wrong = ranges.copy()
    heard = (ranges > 0).any(1).sum(0)
    wrong[:40, :, np.argsort(heard)[:-1]] = 0.0
    learned = pos + np.array([40.0, 0.0, 0.0])
    online = OnlineGO(anchors, replace_cfg(sigma_learned=0.5, learned_max_anchors=2), 2)
    est = np.stack([online.update(t[i], wrong[i], learned[i] if i < 40 else None) for i in range(len(t))])
    assert np.linalg.norm(est[:40].mean(1) - pos[:40].mean(1), axis=1).mean() > 10  # it did start wrong
    assert rmse_mid(est[200:], pos[200:]) < 0.5


def replace_cfg(**kw):
    from dataclasses import replace

    return replace(CFG, **kw)


def test_a_track_starts_on_one_anchor_without_a_restart():
    """Rows with one anchor and no learner: both tags start at one point (no multilateration),
    the second is moved by the lever so the lever factor has a direction; no update fails."""
    _, anchors, t, pos, ranges = simulate(rows=200, seed=6)
    one = ranges.copy()
    heard = (ranges > 0).any(1).sum(0)
    one[:30, :, np.argsort(heard)[:-1]] = 0.0
    online = OnlineGO(anchors, CFG, 2)
    est = np.stack([online.update(t[i], one[i]) for i in range(len(t))])
    assert online.restarts == 0 and np.isfinite(est).all()
    assert rmse_mid(est[120:], pos[120:]) < 0.5
