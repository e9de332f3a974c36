"""Classical baselines on simulated data with known anchors."""

from __future__ import annotations

import json
import os
import signal
import sys
from dataclasses import replace
from pathlib import Path

import mlflow
import numpy as np
import pandas as pd
import pytest
from conftest import cli_ok, compose_cfg, write_ronet

from uloc.baselines.calibration import calibrate_anchors
from uloc.baselines.factors import Factor
from uloc.baselines.geometry import multilaterate
from uloc.baselines.go import (
    GOConfig,
    GOProblem,
    GroundMap,
    gate_learned,
    graph_optimize,
    learned_sigma_from_head,
    path_directions,
    smooth_learned,
)
from uloc.baselines.ranging import fit_place_model, fit_range_model
from uloc.data.sim import SimConfig, sim_anchors, sim_sequence
from uloc.errors import OptionError


def simulate(nlos=0.0, rows=800, seed=0):
    cfg = SimConfig(nlos_prob=nlos)
    rng = np.random.default_rng(seed)
    anchors = sim_anchors(cfg, rng)
    truth, _ = sim_sequence(cfg, anchors, rows, rng)
    t = truth[:, 0]
    pos = truth[:, 1:7].reshape(-1, 2, 3)
    ranges = truth[:, 7:].reshape(-1, 2, cfg.n_anchors, 3)[..., 0]
    return cfg, anchors, t, pos, ranges


def rmse_mid(est, pos):
    return float(np.sqrt(np.mean(np.sum((est.mean(1) - pos.mean(1)) ** 2, axis=1))))


def test_go_recovers_trajectory_within_noise():
    cfg, anchors, t, pos, ranges = simulate()
    init = np.stack([multilaterate(ranges[:, k], anchors)[0] for k in range(2)], 1)
    est = graph_optimize(t, ranges, anchors, init)
    err = rmse_mid(est, pos)
    assert err < 3 * cfg.noise_std, err  # range noise 0.10 m
    assert err < rmse_mid(init, pos)  # the motion prior and lever help
    lever = np.linalg.norm(est[:, 0] - est[:, 1], axis=1)
    assert abs(np.median(lever) - 0.8) < 0.05


def few_anchor_stretch(ranges, start, stop, keep):
    """ranges with only the anchors in ``keep`` heard during steps start..stop."""
    out = ranges.copy()
    drop = np.setdiff1d(np.arange(ranges.shape[2]), keep)
    out[start:stop, :, drop[:, None]] = 0.0
    return out


OUTAGE = slice(300, 500)  # the few-anchor stretch or outage of the 800-step drives below


def test_height_and_speed_priors_help_where_few_anchors_are_heard():
    _, anchors, t, pos, ranges = simulate(rows=800, seed=4)
    heard = (ranges > 0).any(1).sum(0)  # per anchor: steps heard
    keep = np.argsort(heard)[-2:]  # the two most-heard anchors stay
    few = few_anchor_stretch(ranges, 300, 500, keep)
    init = np.stack([multilaterate(few[:, k], anchors)[0] for k in range(2)], 1)
    ground = GroundMap(pos)  # the prior map: here the true path itself
    plain = graph_optimize(t, few, anchors, init)
    height = graph_optimize(t, few, anchors, init, cfg=GOConfig.plain(sigma_height=0.5), ground=ground)
    both = graph_optimize(t, few, anchors, init, cfg=GOConfig.plain(sigma_height=0.5, sigma_speed=5.0), ground=ground)
    stretch = slice(300, 500)
    e_plain, e_height, e_both = (rmse_mid(e[stretch], pos[stretch]) for e in (plain, height, both))
    assert e_height < 0.7 * e_plain, (e_height, e_plain)
    assert e_both < e_plain, (e_both, e_plain)
    # where every anchor is heard the priors cost (almost) nothing
    rest = slice(0, 300)
    assert rmse_mid(both[rest], pos[rest]) < rmse_mid(plain[rest], pos[rest]) + 0.05
    with pytest.raises(ValueError, match="ground"):
        graph_optimize(t, few, anchors, init, cfg=GOConfig.plain(sigma_height=0.5))
    # a map that covers none of the path has no height to give: the same solution as without
    far = GroundMap(pos + np.array([1e4, 0, 0]), max_distance=10.0)
    off_map = graph_optimize(t, few, anchors, init, cfg=GOConfig.plain(sigma_height=0.5), ground=far)
    np.testing.assert_allclose(off_map, plain, atol=0.01)  # solver tolerance; the prior moves it metres


def l_drive(T=400, speed=7.0, radius=10.0, dt=0.05):
    """Both tags (0.8 m apart, along the heading) on a drive at ``speed`` m/s: 60 m along x, a
    quarter circle of ``radius`` m, then along y. Returns t (T,) and the positions (T, 2, 3)."""
    s = np.arange(T) * dt * speed  # the arc length
    a, arc = 60.0, np.pi / 2 * radius
    phi = np.clip((s - a) / radius, 0, np.pi / 2)
    xy = np.where((s < a)[:, None], np.stack([s, 0 * s], 1),
                  np.where((s < a + arc)[:, None], np.stack([a + radius * np.sin(phi), radius * (1 - np.cos(phi))], 1),
                           np.stack([np.full_like(s, a + radius), radius + s - a - arc], 1)))
    heading = np.stack([np.cos(phi), np.sin(phi)], 1)
    mid = np.c_[xy, np.zeros(T)]
    lever = 0.4 * np.c_[heading, np.zeros(T)]
    return np.arange(T) * dt, np.stack([mid + lever, mid - lever], 1)


def test_path_directions_are_the_drives_own_and_unknown_where_it_stands():
    t, pos = l_drive()
    d = path_directions(pos, t)
    assert d.shape == (len(t), 2, 2)
    np.testing.assert_allclose(d[10:50, 0], [[7.0, 0.0]] * 40, atol=1e-9)  # along x at 7 m/s
    np.testing.assert_allclose(d[-50:-10, 1], [[0.0, 7.0]] * 40, atol=1e-9)  # then along y
    stand = pos.copy()
    stand[100:] = stand[100]  # stops at step 100
    assert np.isnan(path_directions(stand, t)[102:]).all() and np.isfinite(path_directions(stand, t)[:99]).all()
    with pytest.raises(ValueError, match="directions"):
        GroundMap(pos, directions=d[:10])


def test_road_prior_holds_a_one_anchor_stretch_to_the_mapped_path():
    # 10 s with one anchor heard, through a turn at 7 m/s: the range leaves a circle, and the
    # motion priors (zero velocity, constant velocity) cut the corner and lag; the mapped path
    # (here a training drive along it) fixes the distance across it
    t, pos = l_drive()
    anchors = np.array([[0.0, 25, 3], [40, -25, 3], [90, 20, 3], [50, 80, 3]])
    rng = np.random.default_rng(0)
    ranges = np.linalg.norm(pos[:, :, None] - anchors[None, None], axis=-1) + rng.normal(0, 0.1, (len(t), 2, 4))
    ranges[120:320, :, 1:] = 0.0
    init = np.stack([multilaterate(ranges[:, k], anchors)[0] for k in range(2)], 1)
    ground = GroundMap(pos, directions=path_directions(pos, t))
    base = GOConfig.plain(sigma_height=0.5, sigma_speed=0.5)
    stretch = slice(120, 320)
    plain = graph_optimize(t, ranges, anchors, init, cfg=base, ground=ground)
    road = graph_optimize(t, ranges, anchors, init, cfg=replace(base, sigma_road=1.0), ground=ground)
    e_plain, e_road = rmse_mid(plain[stretch], pos[stretch]), rmse_mid(road[stretch], pos[stretch])
    assert e_road < 0.7 * e_plain, (e_road, e_plain)  # 8.9 m -> 5.1 m
    # a map whose paths lie nowhere within road_near, or that knows no directions, says nothing
    part = slice(100, 300)
    speed = replace(base, sigma_height=None)
    ref = graph_optimize(t[part], ranges[part], anchors, init[part], cfg=speed)
    for other in (GroundMap(pos + np.array([0.0, 50, 0]), directions=path_directions(pos, t)), GroundMap(pos)):
        alone = graph_optimize(t[part], ranges[part], anchors, init[part], cfg=replace(speed, sigma_road=1.0),
                               ground=other)
        np.testing.assert_allclose(alone, ref, atol=0.01)
    with pytest.raises(ValueError, match="sigma_road"):
        graph_optimize(t, ranges, anchors, init, cfg=GOConfig.plain(sigma_road=1.0))


def test_time_based_motion_priors_hold_a_drive_through_missing_rows():
    # a straight drive at 7 m/s; for 10 s one anchor is heard and one row a second is kept (MCD
    # keeps no row without a range), and the learner there is 2 s behind. Per step (motion_dt
    # "step") the velocity may change by sigma_acc * 1 s between two rows and the learner's pull
    # holds the path back; per second ("time") the motion priors span the missing rows
    T, dt = 400, 0.05
    t = np.arange(T) * dt
    mid = np.c_[7.0 * t, np.zeros(T), np.zeros(T)]
    pos = np.stack([mid + [0, 0.4, 0], mid - [0, 0.4, 0]], 1)
    anchors = np.array([[0.0, 30, 3], [60, -30, 3], [120, 30, 3], [140, -30, 3]])
    rng = np.random.default_rng(0)
    ranges = np.linalg.norm(pos[:, :, None] - anchors[None, None], axis=-1) + rng.normal(0, 0.03, (T, 2, 4))
    ranges[120:320, :, 1:] = 0.0
    learned = pos + rng.normal(0, 0.3, pos.shape)
    learned[120:320] = pos[80:280]
    keep = np.ones(T, bool)
    keep[120:320] = False
    keep[120:320:20] = True
    t, ranges, pos, learned = t[keep], ranges[keep], pos[keep], learned[keep]
    init = np.stack([multilaterate(ranges[:, k], anchors)[0] for k in range(2)], 1)
    stretch = (t >= 6.0) & (t < 16.0)
    cfg = GOConfig.plain(sigma_range=0.03, sigma_speed=0.5, sigma_learned=0.1, learned_max_anchors=2)
    per_step = graph_optimize(t, ranges, anchors, init, cfg=cfg, learned=learned)
    per_second = graph_optimize(t, ranges, anchors, init, cfg=replace(cfg, motion_dt="time"), learned=learned)
    e_step, e_time = rmse_mid(per_step[stretch], pos[stretch]), rmse_mid(per_second[stretch], pos[stretch])
    assert e_time < 0.3 * e_step, (e_time, e_step)  # 3.5 m -> 0.4 m
    # where no row is missing the two are the same priors
    dense = slice(0, 100)
    a = graph_optimize(t[dense], ranges[dense], anchors, init[dense], cfg=cfg, learned=learned[dense])
    b = graph_optimize(t[dense], ranges[dense], anchors, init[dense], cfg=replace(cfg, motion_dt="time"),
                       learned=learned[dense])
    np.testing.assert_allclose(a, b, atol=0.01)
    with pytest.raises(ValueError, match="motion_dt"):
        graph_optimize(t[dense], ranges[dense], anchors, init[dense], cfg=GOConfig.plain(motion_dt="seconds"))


def test_stitch_prior_starts_each_window_where_the_last_one_ended():
    # a straight drive at 7 m/s, one anchor heard from step 90 on; there GO's start (a held
    # multilateration fix) is 45 m off and the learner 25 m ahead. Each window re-solving its
    # overlap freely settles elsewhere than the one before and the stitch jumps; tied to the
    # previous solution at its first two steps, each window goes on from it
    T, dt = 600, 0.05
    t = np.arange(T) * dt
    mid = np.c_[7.0 * t, np.zeros(T), np.zeros(T)]
    pos = np.stack([mid + [0, 0.4, 0], mid - [0, 0.4, 0]], 1)
    anchors = np.array([[0.0, 30, 3], [60, -30, 3], [120, 30, 3], [140, -30, 3], [200, 30, 3]])
    rng = np.random.default_rng(0)
    ranges = np.linalg.norm(pos[:, :, None] - anchors[None, None], axis=-1) + rng.normal(0, 0.03, (T, 2, 5))
    ranges[90:, :, 1:] = 0.0
    init = np.stack([multilaterate(ranges[:, k], anchors)[0] for k in range(2)], 1)
    init[90:] = pos[90] + [40, 20, 0]
    learned = np.full(pos.shape, np.nan)
    learned[90:] = pos[90:] + [25, 0, 0]
    cfg = GOConfig.plain(sigma_range=0.03, window=100, overlap=20, motion_dt="time", sigma_speed=0.5, sigma_learned=0.1,
                   learned_max_anchors=2)
    free = graph_optimize(t, ranges, anchors, init, cfg=cfg, learned=learned)
    tied = graph_optimize(t, ranges, anchors, init, cfg=replace(cfg, sigma_stitch=0.1), learned=learned)
    step = lambda X: np.linalg.norm(np.diff(X.mean(1), axis=0), axis=1)  # noqa: E731  (the truth: 0.35 m)
    assert step(free).max() > 10 and step(tied).max() < 2.5, (step(free).max(), step(tied).max())  # 11.7 -> 1.9
    assert rmse_mid(tied, pos) < 0.5 * rmse_mid(free, pos)  # 5.0 -> 1.6 m
    # the first window has no previous one: the same either way
    np.testing.assert_array_equal(free[:80], tied[:80])
    with pytest.raises(ValueError, match="sigma_stitch"):
        GOProblem(t[:10], ranges[:10], anchors).window(0, 10, GOConfig.plain(), None, stitch=init[:2])


def test_learned_prior_fills_a_few_anchor_stretch_and_yields_to_the_ranges():
    _, anchors, t, pos, ranges = simulate(rows=800, seed=4)
    heard = (ranges > 0).any(1).sum(0)
    few = few_anchor_stretch(ranges, 300, 500, np.argsort(heard)[-1:])  # one anchor heard
    init = np.stack([multilaterate(few[:, k], anchors)[0] for k in range(2)], 1)
    rng = np.random.default_rng(0)
    learned = pos + rng.normal(0.0, 0.5, pos.shape)  # a learner good to 0.5 m per axis
    learned[:20] = np.nan  # no window ends there yet: no factor
    cfg = GOConfig.plain(sigma_learned=1.0)
    plain = graph_optimize(t, few, anchors, init)
    hybrid = graph_optimize(t, few, anchors, init, cfg=cfg, learned=learned)
    stretch, rest = slice(300, 500), slice(20, 300)
    e_plain, e_hybrid = rmse_mid(plain[stretch], pos[stretch]), rmse_mid(hybrid[stretch], pos[stretch])
    assert e_hybrid < 0.25 * e_plain and e_hybrid < 1.0, (e_hybrid, e_plain)  # 3.6 m -> 0.7 m
    # where the anchors are heard a learner 40 m off (a place it knows, off its map) moves GO by
    # centimetres: the robust prior's pull is bounded and the ranges outvote it
    wrong = pos + np.array([40.0, 0.0, 0.0])
    pulled = graph_optimize(t, ranges, anchors, init, cfg=cfg, learned=wrong)
    alone = graph_optimize(t, ranges, anchors, init)
    assert rmse_mid(pulled[rest], pos[rest]) < rmse_mid(alone[rest], pos[rest]) + 0.1
    # the prior only where no tag hears more than two anchors: the stretch as well, the rest untouched
    few_only = GOConfig.plain(sigma_learned=1.0, learned_max_anchors=2)
    hybrid2 = graph_optimize(t, few, anchors, init, cfg=few_only, learned=learned)
    assert rmse_mid(hybrid2[stretch], pos[stretch]) < 0.25 * e_plain
    # (the checks of equal solutions run on 250 steps: a solve's cost grows with its length)
    ok = np.flatnonzero(((ranges > 0).sum(-1) >= 3).any(1))[:250]  # some tag hears three or more: no factor
    np.testing.assert_allclose(graph_optimize(t[ok], ranges[ok], anchors, init[ok], cfg=few_only, learned=wrong[ok]),
                               graph_optimize(t[ok], ranges[ok], anchors, init[ok]), atol=0.01)
    # no learned positions at all: the plain solution (to the solver's tolerance in the one-anchor
    # stretch, where the problem is flat; the prior moves it metres)
    part = slice(200, 450)  # 100 steps before the stretch, 150 in it
    none = graph_optimize(t[part], few[part], anchors, init[part], cfg=cfg, learned=np.full_like(pos[part], np.nan))
    np.testing.assert_allclose(none, graph_optimize(t[part], few[part], anchors, init[part]), atol=0.1)
    with pytest.raises(ValueError, match="learned"):  # learned positions without their sigma
        graph_optimize(t, few, anchors, init, cfg=GOConfig.plain(), learned=pos)
    with pytest.raises(ValueError, match="learned"):
        graph_optimize(t, few, anchors, init, cfg=cfg, learned=pos[:10])


@pytest.fixture(scope="module")
def jumpy_outage():
    """An 800-step drive with a 10 s outage (steps 300-500, no anchor heard) and a learner 0.5 m
    off, and 20 m off at a random 40 % of its steps (``wrong``); no estimate for the first 20.
    Returns t, the ranges, anchors, GO's start, the positions, the learned positions, wrong, and
    GO's error in the outage with that learner's raw estimates as its prior (sigma_learned 1 m):
    the three tests below compare with it (one xdist group, so it is solved once)."""
    _, anchors, t, pos, ranges = simulate(rows=800, seed=4)
    few = few_anchor_stretch(ranges, 300, 500, np.array([], int))
    init = np.stack([multilaterate(few[:, k], anchors)[0] for k in range(2)], 1)
    rng = np.random.default_rng(0)
    learned = pos + rng.normal(0.0, 0.5, pos.shape)
    wrong = rng.random(len(pos)) < 0.4
    learned[wrong] += np.array([20.0, 0.0, 0.0])
    learned[:20] = np.nan
    raw = graph_optimize(t, few, anchors, init, cfg=GOConfig.plain(sigma_learned=1.0), learned=learned)
    return t, few, anchors, init, pos, learned, wrong, rmse_mid(raw[OUTAGE], pos[OUTAGE])


@pytest.mark.xdist_group("jumpy_outage")
def test_smoothed_learned_prior_drops_a_jumpy_learners_jumps(jumpy_outage):
    # the running median keeps a steady drive and drops isolated jumps; NaN steps stay out
    line = np.zeros((60, 2, 3))
    line[:, :, 0] = np.arange(60.0)[:, None] * 0.3  # 0.3 m per step
    jumpy = line.copy()
    jumpy[[15, 30, 31, 45], :, 1] += 25.0
    jumpy[:5] = np.nan
    smooth = smooth_learned(jumpy, 3)
    assert np.isnan(smooth[:5]).all()
    np.testing.assert_allclose(smooth[8:-3], line[8:-3], atol=0.3 + 1e-9)  # within a step of the line
    np.testing.assert_array_equal(smooth_learned(line, 0), line)
    with pytest.raises(ValueError, match="learned_smooth"):
        smooth_learned(line, -1)
    # in an outage (no anchor heard) a learner that is 20 m off at 40 % of its steps drags GO; from its
    # running median much less
    t, few, anchors, init, pos, learned, _, e_raw = jumpy_outage
    med = graph_optimize(t, few, anchors, init, cfg=GOConfig.plain(sigma_learned=1.0, learned_smooth=10), learned=learned)
    e_med = rmse_mid(med[OUTAGE], pos[OUTAGE])
    assert e_med < 0.75 * e_raw, (e_med, e_raw)  # 1.53 m -> 1.05 m


@pytest.mark.xdist_group("jumpy_outage")
def test_learned_prior_without_the_learners_jumps(jumpy_outage):
    # a position farther than learned_jump m from the running median is dropped (NaN: no prior there)
    line = np.zeros((60, 2, 3))
    line[:, :, 0] = np.arange(60.0)[:, None] * 0.3
    jumpy = line.copy()
    jumpy[[15, 30, 31], 0, 1] += 25.0
    jumpy[:5] = np.nan
    gated = gate_learned(jumpy, GOConfig.plain(learned_jump=5.0, learned_jump_window=3))
    dropped = ~np.isfinite(gated).all(axis=-1)
    expected = np.zeros((60, 2), bool)
    expected[:5] = True
    expected[[15, 30, 31], 0] = True
    np.testing.assert_array_equal(dropped, expected)
    np.testing.assert_array_equal(gated[~dropped], jumpy[~dropped])
    np.testing.assert_array_equal(gate_learned(jumpy, GOConfig.plain()), jumpy)  # off
    with pytest.raises(ValueError, match="learned_jump"):
        gate_learned(jumpy, GOConfig.plain(learned_jump=5.0, learned_jump_window=0))
    # in an outage a learner 20 m off at 40 % of its steps drags GO; without its jumps much less
    t, few, anchors, init, pos, learned, _, e_raw = jumpy_outage
    cfg = GOConfig.plain(sigma_learned=1.0, learned_jump=5.0, learned_jump_window=20)  # (± 1 s: this drive turns)
    jump = graph_optimize(t, few, anchors, init, cfg=cfg, learned=learned)
    e_jump = rmse_mid(jump[OUTAGE], pos[OUTAGE])
    assert e_jump < 0.7 * e_raw, (e_jump, e_raw)  # 1.53 m -> 0.94 m


@pytest.mark.xdist_group("jumpy_outage")
def test_learned_prior_weakened_where_the_head_is_unsure(jumpy_outage):
    # the sigma per step and tag: sigma_learned x max(1, head / ref), the head the root of the
    # summed variances; no estimate (NaN): sigma_learned
    cfg = GOConfig.plain(sigma_learned=0.1, learned_sigma_ref=2.0)
    std = np.array([[[0.5, 0.5, 0.1], [3.0, 4.0, 0.0]], [[np.nan] * 3, [12.0, 0.0, 16.0]]])
    np.testing.assert_allclose(learned_sigma_from_head(std, cfg), [[0.1, 0.25], [0.1, 1.0]])
    steep = GOConfig.plain(sigma_learned=0.1, learned_sigma_ref=2.0, learned_sigma_power=3.0)
    np.testing.assert_allclose(learned_sigma_from_head(std, steep), [[0.1, 0.1 * 2.5**3], [0.1, 100.0]])
    with pytest.raises(ValueError, match="learned_sigma_ref"):
        learned_sigma_from_head(std, GOConfig.plain(sigma_learned=0.1))
    # in an outage a learner 20 m off at 40 % of its steps drags GO; if its head says so there
    # (sigma 20 m against 0.5 m) the prior at those steps is weak and GO keeps to the good ones
    t, few, anchors, init, pos, learned, wrong, e_raw = jumpy_outage
    std = np.full(pos.shape, 0.5 / np.sqrt(3))
    std[wrong] = 20.0 / np.sqrt(3)
    cfg = GOConfig.plain(sigma_learned=1.0, learned_sigma_ref=0.5)  # (without learned_sigma: the raw prior)
    head = graph_optimize(t, few, anchors, init, cfg=cfg, learned=learned,
                          learned_sigma=learned_sigma_from_head(std, cfg))
    e_head = rmse_mid(head[OUTAGE], pos[OUTAGE])
    assert e_head < 0.7 * e_raw, (e_head, e_raw)  # 1.53 m -> 0.94 m
    # a head that is sure everywhere (sigma_learned at every step): the plain prior's solution
    part = slice(250, 400)
    sure = np.full(pos.shape[:2], cfg.sigma_learned)[part]
    np.testing.assert_allclose(
        graph_optimize(t[part], few[part], anchors, init[part], cfg=cfg, learned=learned[part], learned_sigma=sure),
        graph_optimize(t[part], few[part], anchors, init[part], cfg=cfg, learned=learned[part]), atol=1e-9)
    with pytest.raises(ValueError, match="learned_sigma"):
        graph_optimize(t[part], few[part], anchors, init[part], cfg=cfg, learned=learned[part], learned_sigma=sure[:5])
    with pytest.raises(ValueError, match="learned_sigma"):
        graph_optimize(t[part], few[part], anchors, init[part], cfg=cfg, learned=learned[part], learned_sigma=-sure)


def test_ground_map_is_the_nearest_training_height_on_the_map_only():
    ground = GroundMap(np.array([[0.0, 0, 1], [10, 0, 5], [np.nan, 0, 0]]), max_distance=10.0)
    np.testing.assert_allclose(ground(np.array([[1.0, 1], [9, -2], [100, 0]])), [1, 5, np.nan])
    assert GroundMap(np.array([[0.0, 0, 1]]), max_distance=None)(np.array([[500.0, 0]]))[0] == 1


def test_robust_loss_beats_least_squares_with_nlos():
    _, anchors, t, pos, ranges = simulate(nlos=0.25, seed=1)
    init = np.stack([multilaterate(ranges[:, k], anchors)[0] for k in range(2)], 1)
    robust = rmse_mid(graph_optimize(t, ranges, anchors, init, cfg=GOConfig.plain(loss="huber")), pos)
    plain = rmse_mid(graph_optimize(t, ranges, anchors, init, cfg=GOConfig.plain(loss="linear")), pos)
    assert robust < 0.7 * plain, (robust, plain)


def test_outlier_gate_removes_a_persistent_multipath_range():
    """One anchor reads 30 m long for 10 s (multipath): Huber bounds its pull but keeps it; the
    gate's rounds drop it and land near the truth. Without outliers the gate changes nothing."""
    _, anchors, t, pos, ranges = simulate(nlos=0.0, rows=600, seed=3)
    heard = (ranges > 0).any(1).sum(0)
    worst = np.argmax(heard)
    bad = ranges.copy()
    stretch = slice(200, 400)
    bad[stretch, :, worst] = np.where(bad[stretch, :, worst] > 0, bad[stretch, :, worst] + 30.0, 0.0)
    init = np.stack([multilaterate(bad[:, k], anchors)[0] for k in range(2)], 1)
    huber = graph_optimize(t, bad, anchors, init)
    gated = graph_optimize(t, bad, anchors, init, cfg=GOConfig.plain(outlier_gate=10.0))
    e_huber, e_gated = rmse_mid(huber[stretch], pos[stretch]), rmse_mid(gated[stretch], pos[stretch])
    assert e_gated < 0.5 * e_huber and e_gated < 0.5, (e_gated, e_huber)
    clean_init = np.stack([multilaterate(ranges[:, k], anchors)[0] for k in range(2)], 1)
    plain = graph_optimize(t, ranges, anchors, clean_init)
    np.testing.assert_allclose(graph_optimize(t, ranges, anchors, clean_init, cfg=GOConfig.plain(outlier_gate=10.0)),
                               plain, atol=0.05)


def test_map_start_picks_the_solution_on_the_prior_map():
    """Parked for 10 s, one anchor heard by multipath: anchors 0-2 fit the mirror point (across
    anchors 0-1's line, 60 m off the path) exactly, anchors 0, 1, 3, 5 the truth. From the mirror
    start GO stays there; ``map_start`` re-solves the window from the alternative start and
    keeps the solution on the map (the path driven), which has the lower gated cost. With a map
    through the mirror instead, the off-map solution that explains the ranges better is kept."""
    anchors = np.array([[0.0, 0, 5], [100, 0, 5], [50, 100, 5], [0, 100, 8], [100, 100, -3], [-50, 50, 2]])
    t = np.arange(600) * 0.05
    truth = np.zeros((600, 1, 3))
    truth[:, 0, 0] = 50 + 2.0 * np.clip(t - 10, 0, None)  # parked 10 s, then 2 m/s along +x
    truth[:, 0, 1] = 30.0
    mirror = np.array([50.0, -30, 0])
    ranges = np.linalg.norm(truth[:, :, None] - anchors[None, None], axis=-1)
    ranges[:200, :, 4] = 0.0  # parked: anchors 0-3 and 5
    ranges[200:, :, 5] = 0.0  # driving: anchors 0-4
    ranges[:200, 0, 2] = np.linalg.norm(mirror - anchors[2])  # anchor 2: multipath, fits the mirror
    start = truth.copy()
    start[:200, 0] = mirror  # where the Huber rounds settle from a multilateration start
    alternative = truth.copy()
    alternative[:200, 0] = truth[200, 0]  # e.g. multilateration without anchor 2, held from its first fix
    ground = GroundMap(truth[:, 0])
    kw = dict(outlier_gate=10.0, window=300, overlap=50)
    plain = graph_optimize(t, ranges, anchors, start, cfg=GOConfig.plain(**kw), ground=ground, alternatives=[alternative])
    mapped = graph_optimize(t, ranges, anchors, start, cfg=GOConfig.plain(map_start=20.0, **kw), ground=ground,
                            alternatives=[alternative])
    far = GroundMap(truth[:, 0] + np.array([0.0, -60, 0]))  # a "map" through the mirror point
    kept = graph_optimize(t, ranges, anchors, truth, cfg=GOConfig.plain(map_start=20.0, **kw), ground=far,
                          alternatives=[start])
    err = lambda X: float(np.median(np.linalg.norm(X[:200, 0, :2] - truth[:200, 0, :2], axis=1)))  # noqa: E731
    assert err(plain) > 50, err(plain)
    assert err(mapped) < 1.0, err(mapped)
    assert err(kept) < 1.0, err(kept)
    # on the map already: nothing changes; without a gate or a map: refused
    np.testing.assert_allclose(
        graph_optimize(t, ranges, anchors, truth, cfg=GOConfig.plain(map_start=20.0, **kw), ground=ground,
                       alternatives=[start]),
        graph_optimize(t, ranges, anchors, truth, cfg=GOConfig.plain(**kw), ground=ground))
    with pytest.raises(ValueError, match="map_start"):
        graph_optimize(t, ranges, anchors, start, cfg=GOConfig.plain(map_start=20.0), ground=ground)
    # screened (go.map_start_screen): each start solved briefly first, the best on the map in full;
    # a second start, off the map beyond the mirror, is screened out
    farther = start.copy()
    farther[:200, 0] = mirror + np.array([0.0, -20.0, 0.0])
    screened = graph_optimize(t, ranges, anchors, start, cfg=GOConfig.plain(map_start=20.0, map_start_screen=True, **kw),
                              ground=ground, alternatives=[farther, alternative])
    assert err(screened) < 1.0, err(screened)


def test_learned_check_picks_the_side_of_a_three_anchor_mirror_the_learner_is_on():
    """Three anchors heard: the truth and its mirror across their plane fit the ranges exactly,
    and GO started nearer the mirror settles there. With ``learned_check_anchors=3`` the learned
    prior acts at those steps where the learner agrees with the ranges (1 m off: GO lands on the
    truth), not where it is 60 m off (the same solution as without the check); both back ends."""
    anchors = np.array([[0.0, 0, 0], [100, 0, 0], [50, 100, 30], [0, 100, 5], [100, 100, -3]])
    t = np.arange(200) * 0.05
    truth = np.zeros((200, 1, 3))
    truth[:, 0, 0], truth[:, 0, 1] = 40 + 2.0 * t, 30.0
    ranges = np.linalg.norm(truth[:, :, None] - anchors[None, None], axis=-1)
    ranges[:, :, 3:] = 0.0
    normal = np.cross(anchors[1] - anchors[0], anchors[2] - anchors[0])
    normal /= np.linalg.norm(normal)
    mirror = truth - 2 * ((truth - anchors[0]) @ normal)[..., None] * normal  # 17 m from the truth
    start = truth + 0.6 * (mirror - truth)
    near = truth + np.random.default_rng(0).normal(0, 1.0, truth.shape)
    far = truth + np.array([0.0, 60, 0])
    kw = dict(outlier_gate=10.0, sigma_learned=0.1, learned_max_anchors=2, window=200, overlap=50)
    err = lambda X, Y: float(np.median(np.linalg.norm(X[:, 0] - Y[:, 0], axis=1)))  # noqa: E731
    for backend in ("scipy", "gtsam"):
        go = lambda learned, backend=backend, **more: graph_optimize(  # noqa: E731
            t, ranges, anchors, start, cfg=GOConfig.plain(backend=backend, **kw, **more), learned=learned)
        assert err(go(near), mirror) < 0.1  # the prior does not act at three anchors
        assert err(go(near, learned_check_anchors=3), truth) < 0.5
        np.testing.assert_allclose(go(far, learned_check_anchors=3), go(far), atol=1e-6)
    for bad, match in [(dict(outlier_gate=None), "outlier_gate"), (dict(learned_max_anchors=None), "learned_max_anchors"),
                       (dict(learned_check_anchors=2), "> go.learned_max_anchors"), (dict(mode="online"), "batch")]:
        with pytest.raises(OptionError, match=match):
            GOConfig.plain(**{**kw, "learned_check_anchors": 3, **bad}).check()


def test_learned_agree_keeps_a_learner_that_contradicts_the_ranges_out():
    """Two anchors heard (the learned prior's steps): a learner 40 m off the truth pulls GO away
    from the ranges it contradicts; with ``learned_agree=5`` its prior is off wherever it misses
    the heard ranges by a median of more than 5 m (GO as without a learner), and a learner near
    the truth still acts (both back ends)."""
    from uloc.baselines.factors import learned_steps

    anchors = np.array([[0.0, 0, 5], [100, 0, 5], [50, 100, 8]])
    t = np.arange(200) * 0.05
    truth = np.zeros((200, 1, 3))
    truth[:, 0, 0], truth[:, 0, 1] = 40 + 2.0 * t, 30.0
    ranges = np.linalg.norm(truth[:, :, None] - anchors[None, None], axis=-1)
    ranges[:, :, 2] = 0.0  # anchors 0 and 1 heard
    far = truth + np.array([0.0, 40.0, 0.0])
    near = truth + np.random.default_rng(1).normal(0, 0.5, truth.shape)
    kw = dict(outlier_gate=10.0, sigma_learned=0.1, learned_max_anchors=2, sigma_height=0.5, window=200, overlap=50)
    ground = GroundMap(truth[:, 0])
    cfg = GOConfig.plain(**kw, learned_agree=5.0)
    problem = GOProblem(t, ranges, anchors, learned=far, ground=ground)
    assert not learned_steps(problem.window(0, 200, cfg, None), cfg).any()
    assert learned_steps(replace(problem, learned=near).window(0, 200, cfg, None), cfg).all()
    err = lambda X: float(np.median(np.linalg.norm(X[:, 0, :2] - truth[:, 0, :2], axis=1)))  # noqa: E731
    for backend in ("scipy", "gtsam"):
        go = lambda learned, backend=backend, **more: graph_optimize(  # noqa: E731
            t, ranges, anchors, truth, cfg=GOConfig.plain(backend=backend, **{**kw, **more}), learned=learned,
            ground=ground)
        assert err(go(far)) > 5.0, err(go(far))
        np.testing.assert_allclose(go(far, learned_agree=5.0), go(None, sigma_learned=None), atol=1e-6)
        np.testing.assert_allclose(go(near, learned_agree=5.0), go(near), atol=1e-9)
    with pytest.raises(OptionError, match="learned_agree=5.0: batch GO only"):
        GOConfig.plain(**kw, learned_agree=5.0, mode="online").check()


def _sim_with_power(cfg, anchors, rows, rng):
    """t, tag positions (T, 2, 3), ranges (T, 2, A) and power (T, 2, A, 2) of one simulated sequence."""
    truth, _ = sim_sequence(cfg, anchors, rows, rng)
    uwb = truth[:, 7:].reshape(-1, 2, cfg.n_anchors, 3)  # range, fps, rss
    return truth[:, 0], truth[:, 1:7].reshape(-1, 2, 3), uwb[..., 0], uwb[..., 1:]


def test_range_model_learns_the_nlos_bias_from_power_and_go_uses_it():
    """Simulated NLOS ranges read 8 dB less first-path power and an exponential bias (mean
    1.5 m, median 1.04 m) long: the model finds that bias and a wider spread in the high
    rss - fps bin, and GO with the corrected ranges and their sigmas is far closer to the truth
    where enough anchors are heard (median error)."""
    cfg = SimConfig(nlos_prob=0.3)
    rng = np.random.default_rng(0)
    anchors = sim_anchors(cfg, rng)
    _, pos, ranges, power = _sim_with_power(cfg, anchors, 3000, rng)
    model = fit_range_model(pos, ranges, power, anchors, fps_edges=[-150.0], gap_edges=[6.0])
    assert model.count[0].sum() == 0 and model.count[1].sum() == (ranges > 0).sum()
    los, nlos = model.bias[1]
    assert abs(los) < 0.05 and 0.8 < nlos < 1.3, model.table()
    assert model.spread[1, 1] > 3 * model.spread[1, 0]
    # sigmas relative to the typical (most populated, here line-of-sight) bin
    assert model.relative_sigma(np.array([[-80.0, -78.0], [-90.0, -78.0]])) == pytest.approx(
        [1.0, model.spread[1, 1] / model.spread[1, 0]])
    assert model.bias[0, 0] == model.global_bias  # an empty bin (and row) takes the global values
    t, pos, ranges, power = _sim_with_power(cfg, anchors, 800, rng)
    corrected, rel = model.apply(ranges, power)
    heard = ranges > 0
    assert ((corrected > 0) == heard).all() and (rel[~heard] == 1.0).all()
    err = {}
    for name, r, rs in (("plain", ranges, None), ("model", corrected, rel)):
        init = np.stack([multilaterate(r[:, k], anchors)[0] for k in range(2)], 1)
        est = graph_optimize(t, r, anchors, init, rel_sigma=rs)
        err[name] = float(np.median(np.linalg.norm(est.mean(1) - pos.mean(1), axis=1)))
    assert err["model"] < 0.4 * err["plain"], err
    with pytest.raises(ValueError, match="rel_sigma"):
        graph_optimize(t, corrected, anchors, init, rel_sigma=rel[:, :1])
    with pytest.raises(ValueError, match="increase"):
        fit_range_model(pos, ranges, power, anchors, gap_edges=[6.0, 4.0])


def test_place_model_tells_a_multipath_anchor_from_a_true_one_where_the_tag_is():
    """A straight drive hears anchors 0 and 1 with the same weak first path and anchors 2-4 strong;
    from x = 20 to 40 m anchor 0 reads 30-80 m long, everywhere else every range reads true. The
    power table gives all weak ranges the mixture's spread (tens of metres); the place model gives
    anchor 0's ranges there a spread of tens of metres and every true one about a typical
    range's; no value off the drive, for unheard ranges or a position not solved, nor where a
    cell has fewer than min_count ranges."""
    rng = np.random.default_rng(0)
    x = np.linspace(0.0, 100.0, 2000)
    pos = np.stack([np.stack([x, y + 0 * x, 0.5 + 0 * x], -1) for y in (0.0, 0.8)], 1)  # (T, 2, 3)
    anchors = np.array([[50.0, 40.0, 5.0], [50.0, -40.0, 5.0], [0.0, 0.0, 5.0], [100.0, 0.0, 5.0], [50, 80, 5]])
    ranges = np.linalg.norm(pos[:, :, None] - anchors, axis=-1) + rng.normal(0, 0.1, (2000, 2, 5))
    long = (x >= 20) & (x < 40)
    ranges[long, :, 0] += rng.uniform(30, 80, (long.sum(), 2))
    power = np.empty((2000, 2, 5, 2))
    power[..., :2, :] = [-105.0, -95.0]
    power[..., 2:, :] = [-80.0, -78.0]  # the most populated bin: a typical range
    model = fit_range_model(pos, ranges, power, anchors)
    weak = model.relative_sigma(np.array([-105.0, -95.0]))
    assert weak > 20, model.table()  # the mixture's spread, for the true weak ranges too
    place = fit_place_model(pos, ranges, power, anchors, model)
    at = np.array([[[25.0, 0.0, 0.5]] * 2, [[75.0, 0.0, 0.5]] * 2, [[500.0, 0.0, 0.5]] * 2, [[np.nan] * 3] * 2])
    heard = np.ones((4, 2, 5))
    heard[1, :, 2] = 0.0
    rel = place.relative_sigma(at, heard)
    assert rel[0, :, 0].min() > 20 and rel[0, :, 1:].max() < 3  # multipath / true
    assert rel[1, :, :2].max() < 3 and np.isnan(rel[1, :, 2]).all()  # true ranges / unheard
    assert np.isnan(rel[2:]).all()  # off the drive, no position
    assert (rel[np.isfinite(rel)] >= 1).all()  # never tighter than a typical range
    rows = np.stack([place.row_sigma(at[i], heard[i]) for i in range(len(at))])  # the online localizer's lookup
    np.testing.assert_array_equal(rows, rel)
    none = fit_place_model(pos, ranges, power, anchors, model, min_count=10_000)
    assert none.cells() == 0 and np.isnan(none.relative_sigma(at, heard)).all()
    with pytest.raises(ValueError, match="place cell"):
        fit_place_model(pos, ranges, power, anchors, model, cell=0.0)


def test_the_place_pass_starts_from_multilateration_or_from_the_first_solution(monkeypatch):
    """With a place model GO solves twice; go.place_start says where the second pass starts:
    "first" from the first pass's start (multilateration) again, map start included, "previous"
    from the first pass's solution without a second map start, with the place sigmas in both (the
    solver spied on; a stub place model doubles every heard range's sigma). The two second passes
    are as accurate on clean ranges (RMSE within 1 cm), and so is a quick first pass
    (go.place_first=quick: one robust and one gate round); a wrong value is a one-line error."""
    from uloc.baselines import estimate as est

    class Place:
        def relative_sigma(self, X, ranges):
            return np.where(ranges > 0, 2.0, np.nan)

    calls = []
    real_solve = est.solve

    def spy(problem, init, cfg, progress, alternatives):
        X = real_solve(problem, init, cfg, progress, alternatives)
        calls.append((init.copy(), problem.rel_sigma.copy(), alternatives, X))
        return X

    monkeypatch.setattr(est, "solve", spy)
    _, anchors, t, pos, ranges = simulate(rows=300, seed=1)
    out = {}
    for where in ("first", "previous"):
        calls.clear()
        ground = GroundMap(pos.reshape(-1, 3))  # for the map start (never acting here: on the map)
        cfg = GOConfig.plain(place_start=where, outlier_gate=10.0, map_start=20.0)
        problem = GOProblem(t, ranges, anchors, rel_sigma=np.ones_like(ranges), ground=ground)
        X, counts = est._solve(est.Job("go", problem, cfg, where, place=Place()), bar=False)
        (init1, _, alt1, X1), (init2, rel2, alt2, X2) = calls
        np.testing.assert_array_equal(X, X2)
        np.testing.assert_array_equal(init2, init1 if where == "first" else X1)
        assert alt1 is not None and (alt2 is None) == (where == "previous")  # the map start once
        assert (rel2[ranges > 0] == 2.0).all() and counts == (int((ranges > 0).sum()),) * 2
        out[where] = X
    err = {where: rmse_mid(X, pos) for where, X in out.items()}
    assert err["first"] < 0.3 and abs(err["previous"] - err["first"]) < 0.01, err
    with pytest.raises(OptionError, match="go.place_start=last: choose first or previous"):
        GOConfig.plain(place_start="last").check()
    # go.place_first=quick: the first pass in one robust and one gate round, the second in full
    calls.clear()
    seen = []
    monkeypatch.setattr(est, "solve", lambda p, i, c, *a: seen.append((c.irls_iters, c.gate_iters)) or spy(p, i, c, *a))
    cfg = GOConfig.plain(place_start="previous", place_first="quick", outlier_gate=10.0, map_start=20.0)
    X, _ = est._solve(est.Job("go", problem, cfg, "quick", place=Place()), bar=False)
    assert seen == [(1, 1), (cfg.irls_iters, cfg.gate_iters)] and cfg.gate_iters > 1
    assert abs(rmse_mid(X, pos) - err["previous"]) < 0.01
    with pytest.raises(OptionError, match="go.place_first=half: choose full or quick"):
        GOConfig.plain(place_first="half").check()


def test_multilateration_few_anchor_rule():
    anchors = np.array([[0.0, 0, 5], [50, 0, 5], [0, 50, 5], [50, 50, 8]])
    p = np.array([20.0, 10.0, 0.5])
    d = np.linalg.norm(anchors - p, axis=1)
    ranges = np.array([d, [d[0], d[1], d[2], 0], [d[0], d[1], 0, 0], [d[0], 0, 0, 0]])  # 4, 3, 2, 1 heard
    est, solved = multilaterate(ranges, anchors, z0=0.5)
    assert solved.tolist() == [True, True, False, False]
    np.testing.assert_allclose(est[0], p, atol=1e-3)
    np.testing.assert_allclose(est[1, :2], p[:2], atol=1e-2)  # x, y solved, z from the previous step
    np.testing.assert_allclose(est[2], est[1])  # 2 anchors: held
    np.testing.assert_allclose(est[3], est[1])  # 1 anchor: held


def test_calibration_recovers_anchors():
    cfg, anchors, t, pos, ranges = simulate(rows=3000, seed=2)
    scaled = np.where(ranges > 0, 1.01 * ranges + 0.3, 0.0)  # a ranging model to recover
    cal = calibrate_anchors(pos, scaled)
    err = np.linalg.norm(cal.anchors - anchors, axis=1)
    ok = cal.n_ranges > 500  # anchors the drive hears often enough
    assert ok.sum() >= 5
    assert np.median(err[ok]) < 0.5, err
    assert np.allclose(cal.scale[ok], 1.01, atol=0.02) and np.allclose(cal.offset[ok], 0.3, atol=0.5)


@pytest.mark.slow
def test_baseline_cli_writes_metrics_and_mlflow(tmp_path):
    from uloc.tasks.baseline import baseline

    cfg = compose_cfg(tmp_path, ["data=sim", "data.n_train=2", "data.train_rows=400", "data.test_rows=300",
                                 "method=go", "anchors=calibrated"], config_name="baseline")
    metrics, _ = baseline(cfg)
    out = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert {"test/rmse", "test/rmse/sim_test_0", "test/rmse/sim_test_1", "test/rmse_G"} <= set(out)
    assert out["test/rmse_G_xy"] < 1.0  # metres, on a 120 m x 80 m site
    assert "calib/anchor_error_median" in out
    mlflow.set_tracking_uri(os.environ["MLFLOW_TRACKING_URI"])
    run = mlflow.search_runs(experiment_names=["uloc"], output_format="list")[0]
    assert run.data.tags["model"] == "go" and run.data.tags["task"] == "baseline" and run.info.status == "FINISHED"
    assert run.data.metrics["test/rmse"] == pytest.approx(out["test/rmse"])


@pytest.mark.slow
def test_baseline_with_the_power_range_model_is_tagged_and_checked(tmp_path, capsys):
    """ranging.model=power: GO on simulated data (its fps/rss flag the NLOS ranges) fits and
    prints the model, uses it (another result than plain GO) and is tagged go_power; with
    ranging.place_cell it solves again with the place sigmas (another result) and is tagged
    go_power_place; an unknown model and bad place settings are one-line errors. (The models'
    effects: the tests above.)"""
    from uloc.errors import ULocError
    from uloc.tasks.baseline import baseline

    data = ["data=sim", "data.n_train=2", "data.train_rows=400", "data.test_rows=300", "method=go"]
    metrics, _ = baseline(compose_cfg(tmp_path / "power", [*data, "ranging.model=power"], "baseline"))
    plain, _ = baseline(compose_cfg(tmp_path / "plain", data, "baseline"))
    assert "range model from" in capsys.readouterr().out
    assert np.isfinite(metrics["test/rmse_G"]) and metrics["test/rmse_G"] != plain["test/rmse_G"]
    # ranging.place_cell: a second solve with the place sigmas, tagged apart
    place, _ = baseline(compose_cfg(tmp_path / "place", [*data, "ranging.model=power", "ranging.place_cell=10",
                                                         "ranging.place_min_count=5"], "baseline"))
    out = capsys.readouterr().out
    assert "place model: " in out and "in the second solve" in out
    assert 0 < place["baseline/place_share"] <= 1 and place["test/rmse_G"] != metrics["test/rmse_G"]
    client = mlflow.MlflowClient(os.environ["MLFLOW_TRACKING_URI"])
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()], "tags.task = 'baseline'")
    assert {(r.data.tags["model"], r.data.tags["ranging"]) for r in runs} == {
        ("go_power", "power"), ("go", "None"), ("go_power_place", "power")}
    with pytest.raises(ULocError, match="ranging.model=nlos: choose from null, power"):
        baseline(compose_cfg(tmp_path / "bad", [*data, "ranging.model=nlos"], "baseline"))
    for bad, message in ((["ranging.place_cell=10"], "needs method=go ranging.model=power"),
                         (["ranging.model=power", "ranging.place_cell=0"], "ranging.place_cell=0: a cell size"),
                         (["ranging.model=power", "ranging.place_cell=10", "ranging.place_min_count=0"],
                          "ranging.place_min_count=0: a number")):
        with pytest.raises(ULocError, match=message):
            baseline(compose_cfg(tmp_path / "bad", [*data, *bad], "baseline"))


@pytest.mark.slow
def test_baseline_solves_the_sequences_in_parallel_with_the_same_estimates(tmp_path, capsys):
    from uloc.tasks.baseline import baseline

    data = ["data=sim", "data.n_train=2", "data.train_rows=400", "data.test_rows=300", "method=go",
            "go.map_start=null", "logger=none"]
    one, out1 = baseline(compose_cfg(tmp_path / "one", [*data, "n_jobs=1"], "baseline"))
    two, out2 = baseline(compose_cfg(tmp_path / "two", [*data, "n_jobs=2"], "baseline"))
    assert "for 600 steps (2 processes)" in capsys.readouterr().out
    np.testing.assert_array_equal(out1["estimates"].pred, out2["estimates"].pred)
    assert one["test/rmse"] == two["test/rmse"]


def _group(pgid: int) -> list[int]:
    """The live processes of a process group (Linux /proc; zombies excluded)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG and /proc: Linux")
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_stopping_a_parallel_baseline_stops_its_workers(tmp_path, sig):
    """Ctrl-C (the parent stops its workers) or SIGTERM (they end with it) leaves no solver running."""
    import subprocess
    import time

    env = {k: v for k, v in os.environ.items() if k != "ULOC_NUM_THREADS"}
    proc = subprocess.Popen([sys.executable, "-m", "uloc", "baseline", "data=sim", "data.test_rows=3000",
                             "method=go", "n_jobs=2", "logger=none", "hydra.run.dir=run"], cwd=tmp_path, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 240
        while len(_group(proc.pid)) < 3 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.5)  # the parent, and its two workers once the sequences are submitted
        assert proc.poll() is None and len(_group(proc.pid)) >= 3, "the workers never started"
        time.sleep(2)
        proc.send_signal(sig)
        assert proc.wait(timeout=60) != 0
        deadline = time.monotonic() + 30
        while _group(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert not _group(proc.pid), "worker processes outlived the run"
    finally:
        if _group(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)


def test_a_failed_worker_pool_falls_back_to_this_process(monkeypatch, caplog):
    """A pool whose workers die (memory, a main module they cannot import) loses no sequence."""
    from concurrent.futures.process import BrokenProcessPool

    from uloc.baselines import estimate as est

    class DeadPool:
        def __init__(self, *args, **kwargs):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def submit(self, *args, **kwargs):
            raise BrokenProcessPool("worker died")

    _, anchors, t, pos, ranges = simulate(rows=60, seed=2)
    jobs = {name: est.Job("multilateration", GOProblem(t, ranges, anchors), None, name) for name in ("a", "b")}
    want = est.estimate_all(jobs, 1)
    monkeypatch.setattr(est, "ProcessPoolExecutor", DeadPool)
    with caplog.at_level("WARNING", logger="uloc"):
        got = est.estimate_all(jobs, 2)
    assert list(got) == ["a", "b"] and all(np.array_equal(got[k], want[k]) for k in want)
    assert "solving 2 sequence(s) in this process" in caplog.text


def test_sequences_solved_in_this_process_use_one_blas_thread(monkeypatch):
    """n_jobs=1 (and the fallback above) solves with BLAS on one thread, like the workers, and
    gives the process its threads back afterwards."""
    import threadpoolctl

    from uloc.baselines import estimate as est

    blas = lambda: [p["num_threads"] for p in threadpoolctl.threadpool_info() if p["user_api"] == "blas"]  # noqa: E731
    seen = []
    monkeypatch.setattr(est, "_solve", lambda *a, **k: seen.append(blas()) or (np.zeros(1), (0, 0)))
    with threadpoolctl.threadpool_limits(2, user_api="blas"):
        before = blas()
        got = est.estimate_all({"a": ((), {}), "b": ((), {})}, 1)
        assert blas() == before
    assert list(got) == ["a", "b"] and seen and all(n == [1] * len(before) for n in seen)
    if before and max(before) > 1:  # a BLAS that threads at all: the limit did something
        assert seen[0] != before


@pytest.fixture(scope="module")
def gru_fit(tmp_path_factory):
    """A tiny GRU fit on simulated data (its run folder, with predictions.csv and sim_data/)."""
    from conftest import TINY_SIM

    root = tmp_path_factory.mktemp("gru_fit")
    cli_ok(root, "fit", "model=gru", *TINY_SIM, "hydra.run.dir=fit")
    return root / "fit"


@pytest.mark.slow
def test_fuse_takes_geometry_off_the_training_map(tmp_path, gru_fit):
    """fuse: radius 0 -> every window geometric (the baseline's RMSE), a huge radius -> the
    learner's, no well-posed window -> the learner's; the default rule lies in between and is
    scored and logged like fit."""
    from conftest import TINY_SIM

    data = [a for a in TINY_SIM if a.startswith("data")] + [f"data.root={gru_fit / 'sim_data'}"]
    cli_ok(tmp_path, "baseline", "method=multilateration", *data, "hydra.run.dir=geo")
    learned = json.loads((gru_fit / "metrics.json").read_text())
    geo = json.loads((tmp_path / "geo" / "metrics.json").read_text())
    out = {}
    from uloc.tasks.fuse import fuse

    for radius, frac in (("0", "0"), ("1e9", "0"), ("null", "0.95"), ("0", "1.01")):
        cfg = compose_cfg(tmp_path / f"fuse_{radius}_{frac}", [
            f"learned={gru_fit / 'predictions.csv'}", f"geometry={tmp_path / 'geo' / 'predictions.csv'}",
            *data, f"radius={radius}", f"min_heard_frac={frac}"], "fuse")
        out[radius if frac != "1.01" else "never_posed"], _ = fuse(cfg)
    assert out["0"]["fuse/frac_geometry"] == 1.0
    assert out["0"]["test/rmse"] == pytest.approx(geo["test/rmse"], rel=1e-6)
    assert out["1e9"]["fuse/frac_geometry"] == 0.0
    assert out["1e9"]["test/rmse"] == pytest.approx(learned["test/rmse"], rel=1e-5)
    assert 0.0 <= out["null"]["fuse/frac_geometry"] <= 1.0 and "test/rmse_G" in out["null"]
    assert out["never_posed"]["fuse/frac_geometry"] == 0.0  # geometry only where well posed
    client = mlflow.MlflowClient(os.environ["MLFLOW_TRACKING_URI"])
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()], "tags.task = 'fuse'")
    assert len(runs) == 4 and {r.data.tags["model"] for r in runs} == {"gru+multilateration"}
    assert (tmp_path / "fuse_null_0.95" / "out" / "metrics.json").is_file()


@pytest.mark.slow
def test_smooth_chooses_its_ratio_on_validation_and_is_scored_like_fit(tmp_path, gru_fit):
    """smooth: the checkpoint's test estimates unfiltered are fit's; the ratio is the grid's best
    on validation (or the one given); the run is tagged <model>+cv with the checkpoint's seed;
    bad ratio or gap: one-line errors."""
    from conftest import TINY_SIM

    from uloc.errors import ULocError
    from uloc.evaluation.smoothing import RATIO_GRID, filter_windows
    from uloc.tasks.smooth import smooth

    data = [a for a in TINY_SIM if a.startswith("data")] + [f"data.root={gru_fit / 'sim_data'}"]
    ckpt = next((gru_fit / "checkpoints").glob("best-*.ckpt"))
    learned = json.loads((gru_fit / "metrics.json").read_text())
    out, state = smooth(compose_cfg(tmp_path / "chosen", [f"ckpt_path={ckpt}", *data], "smooth"))
    assert out["smooth/test_unfiltered"] == pytest.approx(learned["test/rmse"], rel=1e-5)
    scores = state["scores"]
    best = min(scores, key=lambda r: scores[r])
    assert set(scores) == {None, *RATIO_GRID} and out["smooth/val"] == scores[best]
    assert out["smooth/applied"] == float(best is not None)
    if best is None:  # validation prefers the raw estimates: the test is left as it is
        assert out["test/rmse"] == pytest.approx(learned["test/rmse"], rel=1e-5)
    fixed, _ = smooth(compose_cfg(tmp_path / "fixed", [f"ckpt_path={ckpt}", *data, "ratio=0.01"], "smooth"))
    assert fixed["smooth/ratio"] == 0.01 and fixed["smooth/applied"] == 1.0
    # its test estimates are the filter over fit's own, sequence by sequence
    raw, smoothed = (pd.read_csv(p / "predictions.csv") for p in (gru_fit, tmp_path / "fixed" / "out"))
    cols = [c for c in raw.columns if c.startswith("pred_")]
    expected = filter_windows(raw.t.values, raw.sequence.values, raw[cols].values, 0.01)
    np.testing.assert_allclose(smoothed[cols].values, expected, atol=2e-6)
    assert np.abs(expected - raw[cols].values).max() > 1e-3  # and it did move them
    client = mlflow.MlflowClient(os.environ["MLFLOW_TRACKING_URI"])
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()], "tags.task = 'smooth'")
    assert len(runs) == 2 and {(r.data.tags["model"], r.data.tags["seed"]) for r in runs} == {("gru+cv", "0")}
    assert (tmp_path / "fixed" / "out" / "predictions.csv").is_file()
    for bad, message in (("ratio=0", "ratio=0: must be a positive number"), ("gap=-1", "gap=-1: must be"),
                         ("ratio=fast", "ratio=fast: must be a positive number")):
        with pytest.raises(ULocError, match=message):
            smooth(compose_cfg(tmp_path / "bad", [f"ckpt_path={ckpt}", *data, bad], "smooth"))


@pytest.mark.slow
def test_baseline_go_with_a_learned_prior_is_tagged_and_checked(tmp_path, gru_fit):
    """baseline method=go learned=<fit run>/predictions.csv: a GO run tagged go+<model> with the
    seed given; a file of other windows, a missing sigma or another method: one-line errors."""
    from conftest import TINY_SIM

    from uloc.errors import ULocError
    from uloc.tasks.baseline import baseline

    data = [a for a in TINY_SIM if a.startswith("data")] + [f"data.root={gru_fit / 'sim_data'}"]
    learned = gru_fit / "predictions.csv"
    cfg = compose_cfg(tmp_path / "hybrid", ["method=go", *data, f"learned={learned}", "seed=3"], "baseline")
    metrics, _ = baseline(cfg)
    # the other two runs without the map start: on sim_test_1, off the tiny training map, it
    # re-solves the window once per anchor (~3/4 of a run's time), and the hybrid run has it
    fast = ["method=go", *data, "go.map_start=null"]
    plain, _ = baseline(compose_cfg(tmp_path / "plain", fast, "baseline"))
    assert np.isfinite(metrics["test/rmse"]) and metrics["test/rmse"] != plain["test/rmse"]
    # (with the head's sigma read from std columns: a ref so large that the prior is unchanged)
    with_std = tmp_path / "with_std.csv"
    frame = pd.read_csv(learned)
    for c in [c for c in frame.columns if c.startswith("pred_pt")]:
        frame["std_" + c[len("pred_"):]] = 1.0
    frame.to_csv(with_std, index=False)
    baseline(compose_cfg(tmp_path / "power", [*fast, f"learned={with_std}", "seed=3", "ranging.model=power",
                                              "go.learned_sigma_ref=1e9", "learned_name=gru", "go.learned_jump=1e9",
                                              "go.sigma_road=1.0"],  # (and the road prior: the paths' directions)
                                     "baseline"))
    client = mlflow.MlflowClient(os.environ["MLFLOW_TRACKING_URI"])
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()], "tags.task = 'baseline'")
    assert {(r.data.tags["model"], r.data.tags["seed"]) for r in runs} == {("go+gru", "3"), ("go", "0"),
                                                                          ("go_power+gru", "3")}
    short = tmp_path / "short.csv"
    pd.read_csv(learned).iloc[:-5].to_csv(short, index=False)
    bad = {"its windows differ": [f"learned={short}"],
           "needs go.sigma_learned": [f"learned={learned}", "go.sigma_learned=null"],
           "go.learned_smooth=-1: a number of steps": [f"learned={learned}", "go.learned_smooth=-1"],
           "needs the learner's std columns": [f"learned={learned}", "go.learned_sigma_ref=1"],
           "go.learned_sigma_ref=0: a head sigma": [f"learned={with_std}", "go.learned_sigma_ref=0"],
           "learned_sigma_ref weighs the learned prior": ["go.learned_sigma_ref=1"],
           "go.learned_sigma_power=0: a number": [f"learned={with_std}", "go.learned_sigma_ref=1",
                                                  "go.learned_sigma_power=0"],
           "go.learned_jump=0: a distance": [f"learned={learned}", "go.learned_jump=0"],
           "go.learned_jump_window=0: a number of steps": [f"learned={learned}", "go.learned_jump_window=0"],
           "go.sigma_road=0: a distance": ["go.sigma_road=0"],
           "go.road_near=-1: a distance": ["go.road_near=-1"],
           "go.road_max_anchors=1.5: a number of anchors": ["go.road_max_anchors=1.5"],
           "go.motion_dt=seconds: choose step or time": ["go.motion_dt=seconds"],
           "go.sigma_stitch=0: a distance": ["go.sigma_stitch=0"],
           "go.learned_max_anchors=-1: a number of anchors": [f"learned={learned}", "go.learned_max_anchors=-1"],
           "not found": [f"learned={tmp_path / 'nope.csv'}"]}
    for message, overrides in bad.items():
        with pytest.raises(ULocError, match=message):
            baseline(compose_cfg(tmp_path / "bad", ["method=go", *data, *overrides], "baseline"))
    with pytest.raises(ULocError, match="prior of method=go"):
        baseline(compose_cfg(tmp_path / "bad", ["method=multilateration", *data, f"learned={learned}"], "baseline"))


def test_interpolate_gaps_moves_through_unsolved_steps():
    from uloc.baselines.geometry import interpolate_gaps

    t = np.arange(6, dtype=float)
    p = np.array([[0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 0, 0], [4, 2, 0], [4, 2, 0]], dtype=float)
    solved = np.array([True, True, False, False, True, False])
    out = interpolate_gaps(t, p, solved)
    np.testing.assert_allclose(out[:, 0], [0, 1, 2, 3, 4, 4])
    np.testing.assert_allclose(out[:, 1], [0, 0, 2 / 3, 4 / 3, 2, 2])


def test_breakdown_traces_the_error_to_its_segment(tmp_path):
    """breakdown: per-segment RMSE of the tags' midpoint; the segment that holds the error has
    all of the sequence's squared error, 'all' is the sequence's RMSE; bad files, unknown sequences and
    segment lengths that are not finite numbers > 0 fail in one line naming them."""
    from uloc.errors import ULocError
    from uloc.tasks.breakdown import breakdown

    t = np.arange(0, 60, 0.05)  # 60 s at 50 ms
    frame = {"sequence": ["s1"] * len(t), "t": 1000.0 + t}
    rng = np.random.default_rng(0)
    label = rng.normal(size=(len(t), 2, 3)) * 10
    pred = label.copy()
    pred[(t >= 20) & (t < 40), :, 0] += 3.0  # both tags 3 m off in x from 20 s to 40 s
    pred[:, 0, 1] += 0.5
    pred[:, 1, 1] -= 0.5  # opposite offsets of the two tags: the midpoint is exact
    for k in range(2):
        for i, a in enumerate("xyz"):
            frame[f"pred_pt{k}{a}"] = pred[:, k, i]
            frame[f"label_pt{k}{a}"] = label[:, k, i]
    path = tmp_path / "predictions.csv"
    pd.DataFrame(frame).to_csv(path, index=False)
    cfg = compose_cfg(tmp_path, [f"predictions={path}"], "breakdown")
    metrics, out = breakdown(cfg)
    table = out["table"].set_index("segment")
    assert list(table.index) == [0, 1, 2, "all"]
    assert table.loc[1, "rmse"] == pytest.approx(3.0) and table.loc[1, "share"] == pytest.approx(1.0)
    assert table.loc[0, "rmse"] == pytest.approx(0.0, abs=1e-9) and table.loc[2, "share"] == pytest.approx(0.0)
    assert table.loc["all", "rmse"] == pytest.approx(3.0 / np.sqrt(3)) == metrics["breakdown/rmse/s1"]
    assert (tmp_path / "out" / "breakdown.csv").is_file()

    with pytest.raises(ULocError, match="sequence=nope: not in"):
        breakdown(compose_cfg(tmp_path, [f"predictions={path}", "sequence=nope"], "breakdown"))
    for seconds in ("0", "-5", "inf", "abc"):
        with pytest.raises(ULocError, match=rf"^seconds={seconds}: must be a finite number > 0$"):
            breakdown(compose_cfg(tmp_path, [f"predictions={path}", f"seconds={seconds}"], "breakdown"))
    from uloc.tasks.breakdown import segment_table

    assert segment_table(pd.DataFrame(frame), np.int64(30))["segment"].tolist() == [0, 1, "all"]
    bad = tmp_path / "bad.csv"
    pd.DataFrame(frame).drop(columns=["label_pt1y"]).to_csv(bad, index=False)
    with pytest.raises(ULocError, match=r"bad.csv: lacks label_pt1y"):
        breakdown(compose_cfg(tmp_path, [f"predictions={bad}"], "breakdown"))
    with pytest.raises(ULocError, match="missing.csv: file not found"):
        breakdown(compose_cfg(tmp_path, [f"predictions={tmp_path / 'missing.csv'}"], "breakdown"))


class ConstantPosition(Factor):
    """A toy prior defined here, outside GO's code: each tag's position tied to one fixed point
    (``sigma`` m), at every step."""

    def __init__(self, cfg, window, point=(0.0, 0.0, 0.0), sigma=1.0):
        super().__init__(cfg, window)
        self.point, self.sigma = np.asarray(point, float), float(sigma)

    def residuals(self, P):
        return ((P - self.point) / self.sigma).ravel()

    def sparsity(self):
        n = self.w.T * self.w.n_tags * 3
        return np.arange(n), np.arange(n)


def test_a_new_prior_is_one_unit_plus_its_config():
    """A factor class written here and named in go.priors (or passed as priors=) acts in GO
    without any change to GO's solver: a strong constant-position prior pulls every estimate
    onto its point, a weak one changes little."""
    _, anchors, t, pos, ranges = simulate(rows=300, seed=2)
    init = np.stack([multilaterate(ranges[:, k], anchors)[0] for k in range(2)], 1)
    base = graph_optimize(t, ranges, anchors, init, cfg=GOConfig.plain())
    point = pos.mean(axis=(0, 1)) + np.array([30.0, 0.0, 0.0])
    strong = {"const": {"_target_": f"{__name__}.ConstantPosition", "point": point.tolist(), "sigma": 0.001}}
    pulled = graph_optimize(t, ranges, anchors, init, cfg=GOConfig.plain(priors=strong))
    assert np.abs(pulled - point).max() < 0.5 and rmse_mid(base, pos) < 1.0
    weak = graph_optimize(t, ranges, anchors, init, cfg=GOConfig.plain(),
                          priors=[(ConstantPosition, {"point": point, "sigma": 1e4})])
    assert np.abs(weak - base).max() < 0.05
    with pytest.raises(ValueError, match="go.priors.bad._target_=numpy.ndarray: not a uloc.baselines.factors"):
        graph_optimize(t, ranges, anchors, init, cfg=GOConfig.plain(priors={"bad": {"_target_": "numpy.ndarray"}}))


def test_go_defaults_have_one_source():
    """GOConfig's defaults are the packaged config's go node, option for option."""
    import dataclasses
    from importlib import resources

    import yaml

    node = yaml.safe_load((resources.files("uloc") / "configs" / "baseline.yaml").read_text())["go"]
    fields = {f.name: f for f in dataclasses.fields(GOConfig)}
    assert set(node) == set(fields)
    cfg = GOConfig()
    assert {k: getattr(cfg, k) for k in node} == node
    assert GOConfig.plain().sigma_height is None and GOConfig.plain().sigma_range == node["sigma_range"]


@pytest.mark.slow
def test_go_on_planar_data_without_a_site_calibrates_its_anchors(tmp_path, capsys):
    """RoNet's layout (2-D labels, no site file): GO with anchors=calibrated fits the anchors to
    the training labels (the tags on the plane z = 0) and scores x, y in centimetres; a learned
    prior in x, y (learned=, at every row) pulls it to the learner's estimates; anchors=surveyed
    is a one-line error naming what is missing."""
    from uloc.errors import ULocError
    from uloc.tasks.baseline import baseline

    write_ronet(tmp_path / "root")
    data = ["data=ronet", f"data.root={tmp_path / 'root'}", "method=go", "logger=none", "go.sigma_range=0.05"]
    plain, _ = baseline(compose_cfg(tmp_path / "go", [*data, "anchors=calibrated"], "baseline"))
    assert "no survey to compare with" in capsys.readouterr().out
    assert 0.5 < plain["test/rmse_cm"] < 6.0, plain  # ranges with 5 cm of noise, eight anchors
    frame = pd.read_csv(tmp_path / "go" / "out" / "predictions.csv")
    assert [c for c in frame.columns if c.startswith(("pred_", "label_"))] == [
        "pred_pt0x", "pred_pt0y", "label_pt0x", "label_pt0y"]
    # a learner that is right everywhere, as the prior at every row: GO follows it
    frame[["pred_pt0x", "pred_pt0y"]] = frame[["label_pt0x", "label_pt0y"]].to_numpy()
    frame.to_csv(tmp_path / "perfect.csv", index=False)
    hybrid, _ = baseline(compose_cfg(tmp_path / "hybrid", [
        *data, "anchors=calibrated", f"learned={tmp_path / 'perfect.csv'}", "go.learned_max_anchors=null",
        "go.sigma_learned=0.01"], "baseline"))
    assert hybrid["test/rmse_cm"] < 0.5 * plain["test/rmse_cm"], (hybrid, plain)
    with pytest.raises(ULocError, match="anchors=surveyed needs the surveyed anchors .*anchors=calibrated"):
        baseline(compose_cfg(tmp_path / "bad", [*data, "anchors=surveyed"], "baseline"))
