"""GO online (go.mode=online): causal, recovers after an outage and after a wrong start."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from test_baselines import l_drive, rmse_mid, simulate
from uloc.baselines import gtsam_backend
from uloc.baselines.go import GOConfig, GOProblem, GroundMap, path_directions
from uloc.baselines.online import OnlineGO, solve_online
from uloc.baselines.ranging import PlaceModel
from uloc.errors import OptionError

pytestmark = pytest.mark.skipif(not gtsam_backend.available(), reason="gtsam not installed")
CFG = GOConfig.plain(sigma_speed=0.5, outlier_gate=10.0, motion_dt="time", mode="online")


def test_an_online_estimate_does_not_depend_on_later_rows():
    _, anchors, t, pos, ranges = simulate(rows=300, seed=3)
    first, _ = solve_online(GOProblem(t, ranges, anchors), CFG)
    later = ranges.copy()
    later[150:] = np.where(later[150:] > 0, later[150:] + np.random.default_rng(0).uniform(0, 30, later[150:].shape), 0)
    second, _ = solve_online(GOProblem(t, later, anchors), CFG)
    np.testing.assert_array_equal(first[:150], second[:150])
    assert np.abs(first[150:] - second[150:]).max() > 0.1  # (and the later rows did change)
    assert rmse_mid(first, pos) < 0.5


def test_online_recovers_after_a_ten_second_outage():
    """No range for 200 rows (10 s at 50 ms): the track coasts on the motion priors, then the
    returning anchors bring it back within 0.5 m in 5 s."""
    _, anchors, t, pos, ranges = simulate(rows=900, seed=4)
    out = ranges.copy()
    out[300:500] = 0.0
    est, _ = solve_online(GOProblem(t, out, anchors), CFG)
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


def test_a_fixed_lag_estimate_refines_the_causal_one_and_waits_only_its_lag():
    """go.online_smooth_lag=20: each row's estimate 20 rows later, refined by them, is better than
    the causal one on noisy ranges, and rows after i + 20 do not change row i's; a lag beyond the
    smoother's window (online_lag 2 s: 40 rows here) leaves the rows their causal estimates."""
    _, anchors, t, pos, ranges = simulate(rows=400, seed=3)
    noisy = np.where(ranges > 0, ranges + np.random.default_rng(1).normal(0, 0.3, ranges.shape), 0)
    causal, _ = solve_online(GOProblem(t, noisy, anchors), CFG)
    late, _ = solve_online(GOProblem(t, noisy, anchors), replace_cfg(online_smooth_lag=20))
    assert rmse_mid(late, pos) < 0.7 * rmse_mid(causal, pos)
    later = noisy.copy()
    later[200:] = np.where(later[200:] > 0, later[200:] + 5.0, 0)
    changed, _ = solve_online(GOProblem(t, later, anchors), replace_cfg(online_smooth_lag=20))
    np.testing.assert_array_equal(late[:180], changed[:180])
    assert np.abs(late[180:200] - changed[180:200]).max() > 0.01  # (rows i + 20 >= 200 did see them)
    beyond, _ = solve_online(GOProblem(t, noisy, anchors), replace_cfg(online_smooth_lag=60))
    np.testing.assert_array_equal(beyond[:-60], causal[:-60])
    for bad, match in [(0, "a number of rows >= 1"), (200, "fewer rows than go.online_keep")]:
        with pytest.raises(OptionError, match=match):
            replace_cfg(online_smooth_lag=bad).check()


def replace_cfg(**kw):
    from dataclasses import replace

    return replace(CFG, **kw)


def test_a_range_hundreds_of_metres_long_does_not_pull_a_fresh_track():
    """No range for 6 s (the track starts again), then 3 s of one anchor whose ranges read 250 m
    long, then every anchor: without go.online_gate_growth the new track follows that range
    hundreds of metres off and is still far off at the end; with it the range is gated against
    the last estimate at a threshold grown with the time since the geometry held the track."""
    _, anchors, t, pos, ranges = simulate(rows=700, seed=4)
    bad = ranges.copy()
    keep = np.argsort((ranges > 0).any(1).sum(0))[-1]
    bad[300:420] = 0.0
    bad[420:480][:, :, [a for a in range(len(anchors)) if a != keep]] = 0.0
    bad[420:480, :, keep] = np.where(bad[420:480, :, keep] > 0, bad[420:480, :, keep] + 250.0, 0.0)
    err = {}
    for growth in (None, 10.0):
        online = OnlineGO(anchors, replace_cfg(online_gate_growth=growth), 2)
        est = np.stack([online.update(t[i], bad[i]) for i in range(len(t))])
        assert online.restarts == 1
        err[growth] = (np.linalg.norm(est[420:480].mean(1) - pos[420:480].mean(1), axis=1).max(),
                       rmse_mid(est[600:], pos[600:]))
    assert err[None][0] > 100 and err[None][1] > 5
    assert err[10.0][0] < 20 and err[10.0][1] < 0.5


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


def test_the_learner_is_asked_only_where_its_prior_acts():
    """go.online_learner=prior: the learner (a function) is called at the rows where no tag hears
    more than learned_max_anchors anchors, and at no other row."""
    _, anchors, t, pos, ranges = simulate(rows=300, seed=6)
    few = ranges.copy()
    heard = (ranges > 0).any(1).sum(0)
    few[100:160, :, np.argsort(heard)[:-2]] = 0.0  # two anchors heard for 3 s
    online = OnlineGO(anchors, replace_cfg(sigma_learned=0.5, learned_max_anchors=2, online_learner="prior"), 2)
    asked = []
    for i in range(len(t)):
        online.update(t[i], few[i], lambda i=i: asked.append(i) or pos[i])
    most = (few > 0).sum(-1).max(-1)
    assert asked and set(asked) == set(np.flatnonzero(most <= 2))


def test_a_place_model_weighs_each_range_by_the_predicted_place():
    """A place model whose cells give one anchor a spread of 100 typical ranges: online, that
    anchor's ranges (here 5 m long) stop pulling the track once it holds, as in the batch
    solve; the sigmas come from the predicted position, so the estimates stay causal."""
    _, anchors, t, pos, ranges = simulate(rows=400, seed=7)
    biased = ranges.copy()
    biased[:, :, 0] = np.where(biased[:, :, 0] > 0, biased[:, :, 0] + 5.0, 0.0)  # inside the 10 m gate
    cells = {(i, j, 0): 100.0 for i in range(-30, 30) for j in range(-30, 30)}  # anchor 0, everywhere
    place = PlaceModel(10.0, pd.Series(cells), 1.0)
    cfg = replace_cfg(loss="linear")  # no robust loss: only the sigmas can discount the anchor
    with_place, found = solve_online(GOProblem(t, biased, anchors), cfg, place=place)
    without, _ = solve_online(GOProblem(t, biased, anchors), cfg)
    assert found[0] > 0.9 * (biased[:, :, 0] > 0).sum() and found[1] == (biased > 0).sum()
    assert rmse_mid(with_place[100:], pos[100:]) < 0.5 < rmse_mid(without[100:], pos[100:])


def test_the_jump_check_follows_a_moving_vehicle():
    """At 15 m/s the learner's own running median over the past 8 s lies 60 m behind it, so a
    jump check against it would drop every estimate; the check against the track's prediction
    plus the learner's recent offset keeps an accurate estimate and drops a 30 m jump."""
    anchors = np.array([[-50.0, -60, 5], [50, -60, 4], [350, -60, 6], [350, 60, 5], [-50, 60, 3], [150, 70, 4]])
    t = np.arange(301) * 0.05
    pos = np.stack([np.stack([15 * t, np.zeros_like(t), np.full_like(t, 0.5)], 1)] * 2, 1)
    pos[:, 1, 0] += 0.8
    ranges = np.linalg.norm(pos[:, :, None] - anchors[None, None], axis=-1)
    learned = pos + np.random.default_rng(1).normal(0, 0.3, pos.shape)
    online = OnlineGO(anchors, replace_cfg(sigma_learned=0.5, learned_max_anchors=None, learned_jump=20.0), 2)
    for i in range(300):
        online.update(t[i], ranges[i], learned[i])
    lagging = np.median(learned[140:300], axis=0)  # the causal form of the batch rule's median
    assert np.linalg.norm(learned[300] - lagging, axis=-1).min() > 20
    predicted = online._predict(t[300])
    assert np.isfinite(online._learned_ok(learned[300], predicted, t[300])).all()
    jumped = online._learned_ok(learned[300] + np.array([30.0, 0, 0]), predicted, t[300])
    assert np.isnan(jumped).all()


def test_the_learners_own_jump_check_drops_its_spikes_not_a_track_held_back():
    """go.online_jump=learner: a vehicle drives at 8 m/s along anchor 0's range circle, the only
    anchor heard after 5 s, rows 0.7 s apart; the zero-velocity prior holds the track back. The
    check against the track drops nearly every learner row once the track has fallen behind; the
    check against the learner's own last rows drops only its two-row 100 m spike."""
    anchors = np.array([[0.0, 0, 5], [200, 0, 4], [0, 200, 6], [-200, 0, 5]])
    t = np.r_[np.arange(100) * 0.05, 5.0 + np.arange(1, 41) * 0.7]
    angle = 8 * t / 40.0
    centre = np.stack([40 * np.cos(angle), 40 * np.sin(angle), np.full_like(t, 0.5)], 1)
    pos = np.stack([centre, centre + np.array([0.8, 0, 0])], 1)
    ranges = np.linalg.norm(pos[:, :, None] - anchors[None, None], axis=-1)
    ranges[100:, :, 1:] = 0.0
    learned = pos + np.random.default_rng(1).normal(0, 0.3, pos.shape)
    learned[125:127] += np.array([100.0, 60, 0])
    dropped = {}
    for mode in ("track", "learner"):
        online = OnlineGO(anchors, replace_cfg(sigma_learned=0.1, learned_f_scale=3.0, learned_max_anchors=2,
                                               learned_jump=20.0, online_jump=mode), 2)
        dropped[mode] = []
        for i in range(len(t)):
            if i and np.isnan(online._learned_ok(learned[i], online._predict(t[i]), t[i])).any():
                dropped[mode].append(i)
            online.update(t[i], ranges[i], learned[i])
    assert dropped["learner"] == [125, 126]
    assert len(dropped["track"]) > 30 and {125, 126} <= set(dropped["track"])


def test_the_road_prior_acts_online_too():
    """go.sigma_road online: the one-anchor turn of test_baselines' road test, row by row; the
    prior across the mapped path at the predicted position brings the stretch closer."""
    t, pos = l_drive()
    anchors = np.array([[0.0, 25, 3], [40, -25, 3], [90, 20, 3], [50, 80, 3]])
    ranges = np.linalg.norm(pos[:, :, None] - anchors[None, None], axis=-1)
    ranges = ranges + np.random.default_rng(0).normal(0, 0.1, ranges.shape)
    ranges[120:320, :, 1:] = 0.0
    ground = GroundMap(pos, directions=path_directions(pos, t))
    err = {}
    for sigma in (None, 1.0):
        online = OnlineGO(anchors, replace_cfg(sigma_height=0.5, sigma_road=sigma), 2, ground=ground)
        est = np.stack([online.update(t[i], ranges[i]) for i in range(len(t))])
        err[sigma] = rmse_mid(est[120:320], pos[120:320])
    assert err[1.0] < 0.85 * err[None], err  # 31.5 m -> 23.5 m


def test_fixed_anchor_ranges_give_the_anchor_key_estimates():
    """go.gtsam_ranges=fixed (a pseudorange to the known anchor, its row's clock pinned) is the
    same graph as range factors to held anchor keys: the same track within 1 cm."""
    _, anchors, t, pos, ranges = simulate(rows=300, seed=3)
    keys, _ = solve_online(GOProblem(t, ranges, anchors), replace(CFG, gtsam_ranges="anchor_keys").check())
    fixed, _ = solve_online(GOProblem(t, ranges, anchors), replace(CFG, gtsam_ranges="fixed").check())
    assert not np.array_equal(fixed, keys)  # two graphs, not one run twice
    assert np.abs(fixed - keys).max() < 0.01
    assert rmse_mid(fixed, pos) < 0.5


def _gap_then_two_anchors(lost, speed_prior="few"):
    """A vehicle at 12 m/s, all six anchors for 5 s, no row for 4 s, then two anchors ahead of
    it and a learner within 0.3 m: the zero-velocity prior at every row with fewer than three
    anchors (online_speed_prior=few) holds the track back, so it falls behind."""
    anchors = np.array([[-50.0, -60, 5], [50, -60, 4], [350, -60, 6], [350, 60, 5], [-50, 60, 3], [150, 70, 4]])
    t = np.r_[np.arange(100) * 0.05, 5.0 + np.arange(100) * 0.05]
    pos = np.stack([np.stack([12 * t, np.zeros_like(t), np.full_like(t, 0.5)], 1)] * 2, 1)
    pos[:, 1, 0] += 0.8
    ranges = np.linalg.norm(pos[:, :, None] - anchors[None, None], axis=-1)
    ranges[100:, :, [0, 1, 4, 5]] = 0.0
    learned = pos + np.random.default_rng(1).normal(0, 0.3, pos.shape)
    online = OnlineGO(anchors, replace_cfg(sigma_learned=0.5, learned_max_anchors=2, learned_jump=20.0,
                                           online_lost=lost, online_speed_prior=speed_prior), 2)
    est = np.stack([online.update(t[i], ranges[i], learned[i]) for i in range(len(t))])
    return online, np.linalg.norm(est.mean(1) - pos.mean(1), axis=1)


def test_a_lost_track_restarts_where_two_anchors_read_too_short():
    """go.online_lost=20: once the track lies 20 m farther from both heard anchors than their
    ranges say, it starts again (at the learner, no longer jump-checked against the old track);
    without the rule it stays behind."""
    kept, err_kept = _gap_then_two_anchors(None)
    lost, err_lost = _gap_then_two_anchors(20.0)
    assert kept.restarts == 0 and err_kept[-20:].min() > 15
    assert lost.restarts >= 1 and err_lost[-20:].min() < 3
    np.testing.assert_array_equal(err_lost[:150], err_kept[:150])  # the same track until it is lost


def test_one_anchor_reading_too_short_does_not_restart_the_track():
    """One anchor's range 50 m too short for 5 s (a stuck reading, as the real data has) is no
    evidence of a lost track: no restart, and the other anchors hold the estimate."""
    _, anchors, t, pos, ranges = simulate(rows=400, seed=4)
    bad = ranges.copy()
    stretch = bad[100:200, :, 0]
    assert (stretch > 0).mean() > 0.5  # anchor 0 is heard there
    bad[100:200, :, 0] = np.where(stretch > 0, np.maximum(stretch - 50.0, 1.0), 0.0)
    online = OnlineGO(anchors, replace_cfg(online_lost=20.0), 2)
    est = np.stack([online.update(t[i], bad[i]) for i in range(len(t))])
    assert online.restarts == 0
    assert rmse_mid(est, pos) < 0.5


def test_the_learner_carries_the_motion_where_its_prior_acts():
    """go.online_speed_prior=unlearned: no zero-velocity prior at the rows where the learned prior
    acts, so through the two-anchor stretch the track keeps up with the vehicle (no restart)."""
    online, err = _gap_then_two_anchors(None, "unlearned")
    assert online.restarts == 0 and err[100:].max() < 1.5


def test_the_online_map_start_moves_a_start_off_the_map_onto_it():
    """Parked for 10 s with anchor 2's range a multipath one that fits the mirror point (across
    anchors 0-1's line, 60 m off the path driven), and only anchors 0-2 heard in the first second:
    the track starts at the mirror, and the gate then holds it there. ``go.online_map_start``
    re-solves its last rows from multilateration without each anchor and moves it onto the map
    (the path), within seconds; off, it stays off until the vehicle drives. With a map through
    the mirror instead, nothing moves; with fewer than three anchors heard, it does not act; with
    no map at all it is refused."""
    from uloc.baselines.go import GroundMap

    anchors = np.array([[0.0, 0, 5], [100, 0, 5], [50, 100, 5], [0, 100, 8], [100, 100, -3], [-50, 50, 2]])
    t = np.arange(400) * 0.05
    truth = np.zeros((400, 1, 3))
    truth[:, 0, 0] = 50 + 2.0 * np.clip(t - 10, 0, None)
    truth[:, 0, 1] = 30.0
    mirror = np.array([50.0, -30, 0])
    ranges = np.linalg.norm(truth[:, :, None] - anchors[None, None], axis=-1)
    ranges[:200, :, 4] = 0.0
    ranges[200:, :, 5] = 0.0
    ranges[:200, 0, 2] = np.linalg.norm(mirror - anchors[2])
    ranges[:20, :, 3] = ranges[:20, :, 5] = 0.0  # the first second: anchors 0-2, which fit the mirror

    def run(cfg, ground, r=ranges):
        online = OnlineGO(anchors, cfg.check(), 1, ground=ground)
        est = np.stack([online.update(t[i], r[i]) for i in range(len(t))])
        return np.linalg.norm(est[:, 0, :2] - truth[:, 0, :2], axis=1), online.map_starts

    cfg = replace(CFG, backend="gtsam", lever=None, map_start=20.0)
    on_map = GroundMap(truth[:, 0])
    err, moved = run(cfg, on_map)
    assert moved == 0 and np.median(err[60:200]) > 50  # off: held at the mirror while parked
    err, moved = run(replace(cfg, online_map_start=30.0), on_map)
    assert moved >= 1 and np.median(err[60:200]) < 1.0, (moved, np.median(err[60:200]))
    err, moved = run(replace(cfg, online_map_start=30.0), GroundMap(truth[:, 0] + np.array([0.0, -60, 0])))
    assert moved == 0  # a map through the mirror: the track there is on it
    two = ranges.copy()
    two[:200, :, 2:] = 0.0  # anchors 0 and 1 only while parked: never three anchors that decide
    _, moved = run(replace(cfg, online_map_start=30.0), on_map, two)
    assert moved == 0
    with pytest.raises(ValueError, match="online_map_start"):
        replace(cfg, online_map_start=30.0, map_start=None).check()
    with pytest.raises(ValueError, match="online_map_start needs the training positions"):
        run(replace(cfg, online_map_start=30.0), None)  # no map: refused, not silently off


@pytest.mark.parametrize("seed,extra,first", [(3, 60.0, 0), (5, 60.0, 1)])
def test_a_start_where_one_tags_multilateration_runs_through_an_nlos_range(monkeypatch, seed, extra, first):
    """The first 12 rows: both tags hear the same four anchors, tag 0 one of them 60 m long (NLOS),
    so the two tags' multilaterations start far apart. The tags start together at the start that
    fits both tags' ranges; left apart, the lever drags them through the smoother's first steps
    and a tag lands tens to hundreds of metres off."""
    _, anchors, t, pos, ranges = simulate(rows=100, seed=seed)
    bad = ranges.copy()
    dist = np.linalg.norm(pos[:, :, None, :] - anchors[None, None], axis=-1)  # (T, tags, A)
    near = np.argsort(dist[0, 0])[first:first + 4]
    bad[:12] = 0.0
    bad[:12][:, :, near] = dist[:12][:, :, near]
    bad[:12, 0, near[1]] += extra

    def first_rows():
        online = OnlineGO(anchors, CFG, 2)
        est = np.stack([online.update(t[i], bad[i]) for i in range(40)])
        return np.linalg.norm(est[:12] - pos[:12], axis=-1).max()

    assert first_rows() < 6.0
    monkeypatch.setattr(OnlineGO, "_agreed", lambda self, out, solved, ranges: out)
    assert first_rows() > 50.0
