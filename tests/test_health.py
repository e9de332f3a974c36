"""Anchor health online (uloc.baselines.health): a biased anchor flagged with its bias, a dead
one flagged, nothing flagged on clean data; the online GO estimate stays finite under every
fault class."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from test_baselines import rmse_mid, simulate
from uloc.baselines import gtsam_backend
from uloc.baselines.go import GOConfig, GroundMap
from uloc.baselines.health import AnchorMonitor
from uloc.baselines.online import OnlineGO
from uloc.baselines.ranging import PlaceModel
from uloc.data.faults import Fault, apply
from uloc.data.readers import Sequence

pytestmark = pytest.mark.skipif(not gtsam_backend.available(), reason="gtsam not installed")
# the recipes' online GO: speed and height priors (the ground map from the same drive, as if trained on it)
CFG = GOConfig.plain(sigma_speed=0.5, sigma_height=0.5, outlier_gate=10.0, motion_dt="time", mode="online")
ROWS = 1200  # 60 s at 50 ms


@pytest.fixture(scope="module")
def drive():
    _, anchors, t, pos, ranges = simulate(nlos=0.05, rows=ROWS, seed=6)
    heard = (ranges > 0).any(1)
    # the place model's table of where each anchor was heard: the same drive, as if trained on it
    cells = {}
    for i in range(len(t)):
        ix, iy = (int(np.floor(v / 10.0)) for v in pos[i].mean(0)[:2])
        for a in np.flatnonzero(heard[i]):
            cells[(ix, iy, int(a))] = cells.get((ix, iy, int(a)), 0) + 1
    keys = [k for k, n in cells.items() if n >= 20]
    place = PlaceModel(10.0, pd.Series(np.ones(len(keys)), index=pd.MultiIndex.from_tuples(keys)), 1.0)
    return anchors, t, pos, ranges, place, GroundMap(pos.reshape(-1, 3))


def faulty(drive, *faults):
    anchors, t, pos, ranges, *_ = drive
    seq = Sequence(name="s", t=t, pos=pos, ranges=ranges, power=None)
    out, _ = apply(seq, [Fault.parse(f, len(anchors)) for f in faults], seed=1)
    return out.ranges


def monitor_run(drive, ranges):
    """(estimates, the flags at each row, the monitor) of online GO plus the monitor."""
    anchors, t, _, _, place, ground = drive
    online = OnlineGO(anchors, CFG, 2, ground=ground)
    mon = AnchorMonitor(anchors, place)
    est, flags = [], []
    for i in range(len(t)):
        e = online.update(t[i], ranges[i])
        mon.update(t[i], ranges[i], e)
        est.append(e)
        flags.append(mon.flags())
    return np.stack(est), flags, mon


def first_flagged(flags, t, anchor, what):
    hits = [t[i] - t[0] for i, f in enumerate(flags) if f.get(anchor, "").startswith(what)]
    return hits[0] if hits else None


def busiest(ranges):
    return int(np.argmax((ranges > 0).sum(axis=(0, 1))))


@pytest.fixture(scope="module")
def clean(drive):
    return monitor_run(drive, drive[3])


def test_clean_data_flags_no_anchor(drive, clean):
    est, flags, _ = clean
    assert not any(flags), [f for f in flags if f][:3]
    assert rmse_mid(est, drive[2]) < 0.5


@pytest.mark.parametrize("meters", [1.0, -1.0])
def test_a_biased_anchor_is_flagged_within_30_s_with_its_bias(drive, meters):
    a = busiest(drive[3])
    est, flags, mon = monitor_run(drive, faulty(drive, {"kind": "bias", "anchor": a, "meters": meters}))
    when = first_flagged(flags, drive[1], a, "bias")
    assert when is not None and when <= 30.0, when
    assert abs(mon.bias()[a] - meters) <= 0.2, mon.bias()[a]
    assert set().union(*flags) == {a}  # no other anchor flagged
    assert np.isfinite(est).all()


def test_a_dead_anchor_is_flagged(drive, clean):
    a = busiest(drive[3])
    est, flags, _ = monitor_run(drive, faulty(drive, {"kind": "dead", "anchor": a, "start": 20.0}))
    when = first_flagged(flags, drive[1], a, "dead")
    assert when is not None and 20.0 < when <= 20.0 + 30.0, when
    assert first_flagged(flags, drive[1], a, "dead") is not None and not any(f.get(a) for f in flags[:390])
    assert np.isfinite(est).all()
    assert rmse_mid(est, drive[2]) <= 2 * rmse_mid(clean[0], drive[2])  # issue 49's bound for a dead anchor


@pytest.mark.parametrize("rank", [0, 1, 2])
def test_a_dead_anchor_costs_at_most_twice_the_clean_rmse(drive, clean, rank):
    """Issue 49's bound on this drive: each of the three most-heard anchors dead for the whole
    drive, online GO within 2x its clean RMSE (1.05-1.19x here; the learner is not involved)."""
    a = int(np.argsort(-(drive[3] > 0).sum(axis=(0, 1)), kind="stable")[rank])
    est, _, _ = monitor_run(drive, faulty(drive, {"kind": "dead", "anchor": a}))
    assert np.isfinite(est).all()
    assert rmse_mid(est, drive[2]) <= 2 * rmse_mid(clean[0], drive[2]), a


@pytest.mark.parametrize("fault", [{"kind": "dropout", "rate": 0.3}, {"kind": "nlos", "rate": 6.0, "meters": 5.0},
                                   {"kind": "scale", "anchor": 2, "factor": 1.01}, {"kind": "swap", "anchors": [2, 3]}])
def test_every_fault_class_leaves_a_finite_estimate(drive, clean, fault):
    """The online estimate under the other fault classes: finite at every row, and for 30 %
    dropout within issue 49's 1.5x the clean run (1.27x here)."""
    est, _, _ = monitor_run(drive, faulty(drive, fault))
    assert np.isfinite(est).all()
    if fault["kind"] == "dropout":
        assert rmse_mid(est, drive[2]) <= 1.5 * rmse_mid(clean[0], drive[2])


def test_bias_correction_brings_a_biased_anchor_back(drive, clean):
    """go.online_bias_correction: a 1 m bias on the busiest anchor costs at most 1.3x the clean
    RMSE with the flagged anchor's ranges corrected, and less than without the correction."""
    from dataclasses import replace

    anchors, t, pos, _, place, ground = drive
    biased = faulty(drive, {"kind": "bias", "anchor": busiest(drive[3]), "meters": 1.0})
    est = {}
    for on in (False, True):
        online = OnlineGO(anchors, replace(CFG, online_bias_correction=on), 2, ground=ground, place=None)
        est[on] = np.stack([online.update(t[i], biased[i]) for i in range(len(t))])
    assert rmse_mid(est[True], pos) <= 1.3 * rmse_mid(clean[0], pos) < rmse_mid(est[False], pos)


def test_anchor_bias_states_hold_a_biased_anchor_within_1_3x(drive, clean):
    """go.online_anchor_bias: each anchor's range bias a key of the smoother (under a 0.5 m
    prior, learned from tags that hear four anchors or more). A +1 m bias on the busiest anchor
    is estimated within 0.2 m and costs at most 1.3x the clean RMSE (1.06x here, 1.04x learned
    from every range; 1.56x without the bias keys), and on the clean drive the biases stay
    within 0.2 m of zero."""
    from dataclasses import replace

    from uloc.errors import OptionError

    anchors, t, pos, _, _, ground = drive
    a = busiest(drive[3])
    biased = faulty(drive, {"kind": "bias", "anchor": a, "meters": 1.0})
    for frm in (4, 1):
        cfg = replace(CFG, online_anchor_bias=0.5, online_anchor_bias_from=frm)
        results = {}
        for name, ranges in (("clean", drive[3]), ("biased", biased)):
            online = OnlineGO(anchors, cfg, 2, ground=ground)
            results[name] = (np.stack([online.update(t[i], ranges[i]) for i in range(len(t))]), online.anchor_bias())
        assert np.abs(results["clean"][1]).max() < 0.2, (frm, results["clean"][1])
        assert abs(results["biased"][1][a] - 1.0) < 0.2, (frm, results["biased"][1])
        assert rmse_mid(results["biased"][0], pos) <= 1.3 * rmse_mid(clean[0], pos), frm
    assert not OnlineGO(anchors, CFG, 2, ground=ground).anchor_bias().any()  # off: no bias keys
    with pytest.raises(OptionError, match="online_anchor_bias=0.5: needs go.gtsam_ranges=fixed"):
        replace(CFG, online_anchor_bias=0.5, gtsam_ranges="anchor_keys").check()


# batch GO on GTSAM with the recipes' priors (no learner)
BATCH = GOConfig.plain(sigma_speed=0.5, sigma_height=0.5, outlier_gate=10.0, motion_dt="time", backend="gtsam")


@pytest.fixture(scope="module")
def batch_clean(drive):
    from uloc.baselines.estimate import Job, estimate
    from uloc.baselines.go import GOProblem

    anchors, t, _, ranges, _, ground = drive
    problem = GOProblem(t, ranges, anchors, ground=ground)
    return problem, estimate(Job("go", problem, BATCH), bar=False)


@pytest.mark.parametrize("rank,meters", [(0, 1.0), (3, -1.0), (6, 1.0)])
def test_batch_bias_check_corrects_a_biased_anchor(drive, batch_clean, rank, meters, capsys):
    """go.bias_check: after batch GO's first pass, a biased anchor's median leave-one-out residual
    over the drive is its bias (within 0.2 m), it alone is flagged, and the second pass on its
    corrected ranges is within issue 49's 1.3x the clean RMSE (1.00x here, 1.16-1.23x
    uncorrected, which the test also asserts is worse). On the clean drive nothing is flagged,
    so the estimates are the plain ones."""
    from dataclasses import replace

    from uloc.baselines.estimate import Job, bias_corrected, estimate
    from uloc.baselines.health import drive_biases
    from uloc.errors import OptionError

    anchors, t, pos, ranges, _, _ = drive
    problem, clean_est = batch_clean
    assert bias_corrected(problem, clean_est, 0.5) is None
    bias, flagged = drive_biases(anchors, t, ranges, clean_est, 0.5)
    assert not flagged and np.nanmax(np.abs(bias)) < 0.2, bias
    a = int(np.argsort(-(ranges > 0).sum(axis=(0, 1)), kind="stable")[rank])
    faulty_problem = replace(problem, ranges=faulty(drive, {"kind": "bias", "anchor": a, "meters": meters}))
    plain = estimate(Job("go", faulty_problem, BATCH), bar=False)
    _, flagged = drive_biases(anchors, t, faulty_problem.ranges, plain, 0.5)
    assert list(flagged) == [a] and abs(flagged[a] - meters) < 0.2, flagged
    checked = estimate(Job("go", faulty_problem, replace(BATCH, bias_check=0.5), "sim"), bar=False)
    assert f"GO sim: anchor {a} reads {flagged[a]:+.2f} m" in capsys.readouterr().out
    assert rmse_mid(checked, pos) <= 1.3 * rmse_mid(clean_est, pos)
    assert rmse_mid(checked, pos) < rmse_mid(plain, pos)
    with pytest.raises(OptionError, match="bias_check=0.5: batch GO only"):
        replace(BATCH, bias_check=0.5, mode="online").check()
