"""Range-only graph optimization (Wang et al. 2017 style) with known anchors.

Unknowns: both tags' positions at every 50 ms step. Factors: range residuals to the anchors
(robust: Huber or Cauchy weights by iteratively reweighted least squares, applied to the range
factors only, so NLOS outliers lose weight while the motion prior and the lever stay quadratic),
the fixed lever between the tags, and a constant-velocity motion prior (second differences
scaled by the step times; weighted per step or per second, ``GOConfig.motion_dt``). Each
reweighted problem is solved with ``scipy.optimize.least_squares`` (trf, sparse Jacobian, lsmr)
over sliding windows of ``window``
steps overlapping by ``overlap``: each window is small and well conditioned, memory and time stay
linear in the sequence length, and the motion prior's correlation length (seconds) is far
shorter than a window, so little is lost against a full-batch solve. Residuals are whitened by
their sigmas, so the robust loss's threshold ``f_scale`` is in units of sigma.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares


@dataclass
class GOConfig:
    sigma_range: float = 0.3  # m
    sigma_acc: float = 2.0  # m/s^2, constant-velocity prior
    lever: float | None = 0.80  # m between the tags; None: no lever factor
    sigma_lever: float = 0.05  # m
    loss: str = "huber"  # huber | cauchy (on the range factors) | linear (plain least squares)
    f_scale: float = 2.0  # robust threshold, in sigmas of the range noise
    irls_iters: int = 4  # reweighting rounds (robust losses)
    window: int = 400  # steps per solve
    overlap: int = 50
    max_nfev: int = 20
    # start of the steps multilateration could not solve (< 3 anchors): hold the last solved
    # position, or interpolate linearly in time between the solved steps around them
    init_gaps: str = "hold"
    # optional priors for stretches with fewer than 3-4 anchors heard (None: off):
    # height: each tag's z near the ground height of the prior map at its xy (the z of the nearest
    # training position), whitened by sigma_height m; with anchors at similar heights z is the
    # worst-determined coordinate, and with 2 anchors it removes the circle of solutions
    sigma_height: float | None = None
    # speed: a zero-velocity prior of sigma_speed m/s on each step, so that a long outage
    # (1-2 anchors for seconds) holds the position instead of extrapolating the velocity
    sigma_speed: float | None = None
    # outlier gate (None: off): after the robust rounds, gate_iters more rounds in which a range
    # whose residual exceeds outlier_gate m gets weight 0: a redescending loss once GO has
    # started near the answer (Huber bounds an NLOS range's pull but never removes it, and a
    # Cauchy loss from the multilateration start settles on wrong points: docs/experiments.md)
    outlier_gate: float | None = None
    gate_iters: int = 2
    # map start (None: off; needs outlier_gate): a window whose solution lies a median of more
    # than map_start m from every training position is solved again from each alternative start
    # (multilateration without one of the anchors: see uloc.tasks.baseline); the alternative
    # within map_near m of the map (median) with the lowest gated range cost replaces it if that
    # cost is no higher than the first solution's. A multipath range can make multilateration
    # start GO at a point off every path, where the Huber rounds settle; the gated cost then
    # prefers the start without that anchor, and the cost rule keeps a solution that is off the
    # map because the vehicle is (an uncovered drive) where it is
    map_start: float | None = None
    map_near: float = 10.0
    # learned prior (None: off): each tag's position tied to a learned model's estimate at that
    # step (``graph_optimize(..., learned=...)``; the CLI reads a fit run's predictions.csv),
    # whitened by sigma_learned m, with a Huber loss of threshold learned_f_scale sigmas on the
    # distance: beyond sigma_learned * learned_f_scale m its pull is constant, so where many
    # consistent ranges are heard they outweigh it (simulated: a learner 40 m off moves GO by
    # centimetres); where 1-2 anchors are heard it supplies what the ranges leave open, instead
    # of a held or drifting position
    sigma_learned: float | None = None
    learned_f_scale: float = 1.0
    # ... only at the steps at which no tag hears more than this many anchors (None: at every
    # step). On MCD, off the training map with about three anchors heard, a prior at every step,
    # or at the steps where one tag hears two, drew GO onto the learner's wrong place there
    # (docs/experiments.md, Idea 4)
    learned_max_anchors: int | None = None
    # ... from the learner's running median (None: its raw estimates): per tag and axis over
    # 2 * learned_smooth + 1 steps. The learner's window ends are 50 ms apart and its single-window
    # errors come and go (tens of metres from one window to the next where few anchors are heard:
    # its input is near empty); a median keeps a steady drive's positions (that of a monotone
    # stretch is its middle value) and drops the jumps
    learned_smooth: int | None = None
    # ... weakened where the learner says it is unsure (None: off): with a Gaussian head's
    # per-step sigma, a tag's prior sigma is sigma_learned * max(1, head / learned_sigma_ref) **
    # learned_sigma_power, head = the root of the sum of the three axes' variances (m; a head's
    # sigma grows less than its error does, hence the power; ``graph_optimize(...,
    # learned_sigma=...)`` takes the result per step and tag). Where one or two anchors are heard
    # the learner's input is near empty and it can be tens of metres off; a head that knows
    # this hands those steps back to the ranges and the motion priors
    learned_sigma_ref: float | None = None
    learned_sigma_power: float = 1.0
    # ... without the learner's jumps (None: off): a tag's learned position is dropped (no prior at
    # that step) where it lies more than learned_jump m from the learner's running median over
    # 2 * learned_jump_window + 1 steps. Where one or two anchors are heard the learner can jump by
    # tens of metres between windows 50 ms apart; a median in place of the raw estimates
    # (learned_smooth) is wrong where the learner is wrong most of the time, while dropping the
    # jumps keeps the raw estimates where they agree with their neighbours
    learned_jump: float | None = None
    learned_jump_window: int = 80
    # road prior (None: off): at the steps at which no tag hears more than road_max_anchors
    # anchors (None: at every step), each tag's distance across the prior map's path, sigma_road
    # m: its xy offset from the nearest training position, within road_near m of the current
    # estimate, along that position's normal (the path's direction there: the training drive's
    # own at that step), both held fixed within a reweighting round like the ground height. Only
    # across the path: a tie to the nearest point itself would hold the vehicle where it was at
    # the round's start. With one or two anchors heard on a mapped road the ranges leave a circle
    # or two points; the road is what a driver knows there. Off the map (farther than road_near)
    # and where the training drive stood still (no direction) it says nothing
    sigma_road: float | None = None
    road_near: float = 5.0
    road_max_anchors: int | None = 2
    # how the motion priors (zero velocity, constant velocity) weigh a step: "step", each step
    # the same whatever its duration (the factors above are per step); "time", as a
    # continuous-time prior (white-noise acceleration, and the zero-velocity prior's integral
    # of the squared speed), whose factor between two steps dt apart is the step one's times
    # sqrt(dt / the sequence's median step). Where every bin is heard (50 ms on MCD) the two
    # are the same; where bins go missing (MCD keeps no row without a range: on its few-anchor
    # stretches, 1-4 rows a second, up to 1.8 s apart) "step" lets the velocity change by
    # sigma_acc * dt between two rows dt apart (at 1.8 s 6x the sigma of the time-based prior,
    # sigma_acc * sqrt(dt * 50 ms)), and weighs the zero-velocity prior over those 1.8 s as much
    # as over one 50 ms bin, so there a learner's pull or a wrong range bends the path cheaply
    motion_dt: str = "step"
    # stitch prior (None: off): each window after the first starts where the previous one's
    # solution is: its first two steps (a position and a velocity) tied to that solution, sigma_stitch
    # m. Without it each window re-solves its overlap freely, and where few anchors are heard two
    # windows can settle on different solutions, which the stitch turns into a jump of metres (on
    # MCD nearly every jump of GO's track of more than 15 m/s above the vehicle's was at a window's
    # first step)
    sigma_stitch: float | None = None


def robust_weights(r: np.ndarray, loss: str, c: float) -> np.ndarray:
    """IRLS weights of whitened residuals r for the robust loss (1 = quadratic)."""
    a = np.abs(r)
    if loss == "huber":
        return np.where(a <= c, 1.0, c / np.maximum(a, 1e-12))
    if loss == "cauchy":
        return 1.0 / (1.0 + (r / c) ** 2)
    if loss == "linear":
        return np.ones_like(r)
    raise ValueError(f"loss must be huber|cauchy|linear, got {loss!r}")


def _range_sigma(ranges, cfg: GOConfig, rel_sigma=None):
    """Each heard range's sigma (m), in the order of ``_range_residuals``: ``cfg.sigma_range``,
    times ``rel_sigma`` (T, tags, A) where a range model gives one (fixed per window: computed
    once, not in every residual evaluation)."""
    if rel_sigma is None:
        return cfg.sigma_range
    return cfg.sigma_range * rel_sigma[ranges > 0]


def _range_residuals(P, ranges, anchors, scale, offset, sigma):
    """The heard ranges' residuals divided by ``sigma`` (m: a scalar, or one per heard range)."""
    heard = ranges > 0  # (T, tags, A)
    dist = np.linalg.norm(P[:, :, None, :] - anchors[None, None], axis=-1)  # (T, tags, A)
    return ((scale * dist + offset - ranges)[heard]) / sigma


def _learned_residuals(P, learned, sigma):
    """(T, tags, 3) offsets from the learned positions whitened by ``sigma`` (m: a scalar, or
    (T, tags, 1) per step and tag); zero where there are none (NaN)."""
    known = np.isfinite(learned).all(axis=-1, keepdims=True)
    return np.where(known, (P - np.where(known, learned, 0.0)) / sigma, 0.0)


def gate_learned(learned: np.ndarray, cfg: GOConfig) -> np.ndarray:
    """The learned positions (T, tags, 3) with NaN at the steps and tags that ``cfg.learned_jump``
    drops (a jump away from the learner's running median); unchanged where it is off."""
    out = learned.astype(float).copy()
    if cfg.learned_jump is None:
        return out
    if not cfg.learned_jump > 0 or not isinstance(cfg.learned_jump_window, int) or cfg.learned_jump_window < 1:
        raise ValueError(f"go.learned_jump must be > 0 m and go.learned_jump_window >= 1 steps, got "
                         f"{cfg.learned_jump}, {cfg.learned_jump_window}")
    known = np.isfinite(out).all(axis=-1)  # (T, tags)
    median = smooth_learned(out, cfg.learned_jump_window)
    with np.errstate(invalid="ignore"):
        out[known & (np.linalg.norm(out - median, axis=-1) > cfg.learned_jump)] = np.nan
    return out


def smooth_learned(learned: np.ndarray, half_width: int) -> np.ndarray:
    """The learned positions (T, tags, 3) after a running median over 2 * half_width + 1 steps, per
    tag and axis; the steps without a position (NaN: before the first window ends) are left out
    and stay NaN. The ends repeat the first and last positions (no shrinking of the window)."""
    from scipy.ndimage import median_filter

    if half_width < 0:
        raise ValueError(f"go.learned_smooth must be >= 0 steps, got {half_width}")
    known = np.isfinite(learned).all(axis=(1, 2))
    out = learned.astype(float).copy()
    if known.any():
        out[known] = median_filter(out[known], size=(2 * int(half_width) + 1, 1, 1), mode="nearest")
    return out


def _motion_weights(t, cfg: GOConfig, dt_typical=None):
    """The motion priors' factors' weights (``GOConfig.motion_dt``): per step pair (T - 1,) for the
    zero-velocity prior and per step triple (T - 2,) for the constant-velocity prior; 1 with
    "step", sqrt(duration / dt_typical) with "time" (dt_typical None: this window's median step)."""
    dt = np.diff(t)
    if cfg.motion_dt == "step" or len(dt) == 0:
        return np.ones(len(dt)), np.ones(max(len(dt) - 1, 0))
    if cfg.motion_dt != "time":
        raise ValueError(f"go.motion_dt must be step|time, got {cfg.motion_dt!r}")
    ref = float(np.median(dt)) if dt_typical is None else float(dt_typical)
    return np.sqrt(dt / ref), np.sqrt(0.5 * (dt[:-1] + dt[1:]) / ref)


def _residuals(x, t, ranges, anchors, scale, offset, cfg: GOConfig, n_tags: int, sqrt_w, z_ground, learned,
               sqrt_w_learned, sigma, sigma_learned, xy_road, motion, stitch):
    """The whitened residuals of one window (``least_squares``'s function); ``motion``: the motion
    priors' weights (:func:`_motion_weights`), computed once per window; ``stitch``: the previous
    window's solution at this one's first steps (``GOConfig.sigma_stitch``), or None."""
    T = len(t)
    w_speed, w_acc = motion
    dt = np.diff(t)
    P = x.reshape(T, n_tags, 3)
    res = [_range_residuals(P, ranges, anchors, scale, offset, sigma) * sqrt_w]
    if z_ground is not None:  # no factor (a zero residual) where the map has no ground height
        on_map = np.isfinite(z_ground)
        res.append(np.where(on_map, (P[..., 2] - np.where(on_map, z_ground, 0.0)) / cfg.sigma_height, 0.0).ravel())
    if learned is not None:
        res.append((_learned_residuals(P, learned, sigma_learned) * sqrt_w_learned[..., None]).ravel())
    if xy_road is not None:  # no factor (a zero residual) where no road is near or it is not used
        q, n = xy_road
        across = np.sum((P[..., :2] - np.nan_to_num(q)) * np.nan_to_num(n), axis=-1)  # 0 where n is NaN
        res.append((across / cfg.sigma_road).ravel())
    if cfg.sigma_speed is not None and T >= 2:
        res.append(((P[1:] - P[:-1]) / dt[:, None, None] / cfg.sigma_speed * w_speed[:, None, None]).ravel())
    if n_tags == 2 and cfg.lever is not None:
        res.append((np.linalg.norm(P[:, 0] - P[:, 1], axis=-1) - cfg.lever) / cfg.sigma_lever)
    if T >= 3:
        v1 = (P[1:-1] - P[:-2]) / dt[:-1, None, None]
        v2 = (P[2:] - P[1:-1]) / dt[1:, None, None]
        acc = (v2 - v1) / (0.5 * (dt[:-1] + dt[1:]))[:, None, None]
        res.append((acc / cfg.sigma_acc * w_acc[:, None, None]).ravel())
    if stitch is not None:
        res.append(((P[: len(stitch)] - stitch) / cfg.sigma_stitch).ravel())
    return np.concatenate(res)


def _stencil_rows(rows, cols, r, T, n_tags, width):
    """Sparsity rows of a finite difference over ``width`` consecutive steps: one row per
    (first step, tag, axis), in the order the residuals are raveled. Returns the next row."""
    for t in range(T - width + 1):
        for k in range(n_tags):
            for i in range(3):
                rows += [r] * width
                cols += [((t + j) * n_tags + k) * 3 + i for j in range(width)]
                r += 1
    return r


def _identity_rows(rows, cols, r, n):
    """Appends rows r..r+n-1, row r+j touching unknown j (a prior on each of the first n unknowns)."""
    cols += range(n)
    rows += range(r, r + n)
    return r + n


def _sparsity(T, ranges, n_tags, cfg: GOConfig, stitched: int = 0):
    rows, cols = [], []
    r = 0
    heard = np.argwhere(ranges > 0)  # (M, 3): t, tag, anchor
    for t, k, _ in heard:
        base = (t * n_tags + k) * 3
        rows += [r] * 3
        cols += [base, base + 1, base + 2]
        r += 1
    if cfg.sigma_height is not None:  # one row per (step, tag): its z
        for t in range(T):
            for k in range(n_tags):
                rows.append(r)
                cols.append((t * n_tags + k) * 3 + 2)
                r += 1
    if cfg.sigma_learned is not None:  # one row per (step, tag, axis)
        r = _identity_rows(rows, cols, r, T * n_tags * 3)
    if cfg.sigma_road is not None:  # one row per (step, tag): its x and y
        cols += [j * 3 + i for j in range(T * n_tags) for i in (0, 1)]
        rows += [r + j for j in range(T * n_tags) for _ in (0, 1)]
        r += T * n_tags
    if cfg.sigma_speed is not None and T >= 2:  # first differences (speed)
        r = _stencil_rows(rows, cols, r, T, n_tags, width=2)
    if n_tags == 2 and cfg.lever is not None:
        for t in range(T):
            rows += [r] * 6
            cols += list(range(t * 6, t * 6 + 6))
            r += 1
    if T >= 3:  # second differences (acceleration)
        r = _stencil_rows(rows, cols, r, T, n_tags, width=3)
    if stitched:  # one row per (first steps, tag, axis)
        r = _identity_rows(rows, cols, r, stitched * n_tags * 3)
    return sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(r, T * n_tags * 3))


def _learned_sigma(cfg: GOConfig, learned_sigma):
    """The learned prior's sigma: ``cfg.sigma_learned``, or per step and tag (T, tags, 1)."""
    return cfg.sigma_learned if learned_sigma is None else np.asarray(learned_sigma, float)[..., None]


def _few_anchors(ranges, most: int) -> np.ndarray:
    """(T,): the steps at which no tag hears more than ``most`` anchors."""
    return (ranges > 0).sum(axis=-1).max(axis=1) <= most


def solve_window(t, ranges, anchors, x0, scale, offset, cfg: GOConfig, ground=None, learned=None,
                 rel_sigma=None, learned_sigma=None, dt_typical=None, stitch=None):
    """One window's tag positions (T, tags, 3); ``dt_typical``: the sequence's median step (s), for
    ``cfg.motion_dt`` "time" (None: this window's); ``stitch``: the previous window's solution at
    this one's first steps (k, tags, 3), for ``cfg.sigma_stitch`` (None: no tie)."""
    T, n_tags = ranges.shape[:2]
    if (cfg.sigma_height is not None or cfg.sigma_road is not None) and ground is None:
        raise ValueError("go.sigma_height and go.sigma_road need the training positions (ground map)")
    if (cfg.sigma_learned is None) != (learned is None):
        raise ValueError("go.sigma_learned and the learned positions go together")
    if stitch is not None and cfg.sigma_stitch is None:
        raise ValueError("the stitch positions need go.sigma_stitch (their sigma)")
    sparsity = _sparsity(T, ranges, n_tags, cfg, 0 if stitch is None else len(stitch))
    motion = _motion_weights(t, cfg, dt_typical)
    x = x0.ravel().astype(float)
    rounds = 1 if cfg.loss == "linear" and cfg.sigma_height is None else cfg.irls_iters
    gate_rounds = 0 if cfg.outlier_gate is None else cfg.gate_iters
    sigma = _range_sigma(ranges, cfg, rel_sigma)
    sigma_learned = _learned_sigma(cfg, learned_sigma)
    learned_on = None  # (T, 1): the steps that get the learned prior (the ranges heard are fixed)
    if learned is not None and cfg.learned_max_anchors is not None:
        learned_on = _few_anchors(ranges, cfg.learned_max_anchors)[:, None]
    road_on = None  # (T,): the steps that get the road prior
    if cfg.sigma_road is not None:
        road_on = np.ones(T, bool) if cfg.road_max_anchors is None else _few_anchors(ranges, cfg.road_max_anchors)
    for i in range(rounds + gate_rounds):
        P = x.reshape(T, n_tags, 3)
        r = _range_residuals(P, ranges, anchors, scale, offset, sigma)
        w = robust_weights(r, cfg.loss, cfg.f_scale)
        if i >= rounds:  # the gate's rounds: residuals in metres
            w = w * (np.abs(r) * sigma <= cfg.outlier_gate)
        sqrt_w = np.sqrt(w)
        # the ground height under the current estimate, held fixed within a round
        z_ground = None if cfg.sigma_height is None else ground(P[..., :2].reshape(-1, 2)).reshape(T, n_tags)
        xy_road = None  # the nearest training xy and its path's normal, also fixed within a round
        if road_on is not None:
            q, n = ground.road(P[..., :2].reshape(-1, 2), cfg.road_near)
            q, n = q.reshape(T, n_tags, 2), n.reshape(T, n_tags, 2)
            n[~road_on] = np.nan
            xy_road = (q, n)
        sqrt_w_learned = None
        if learned is not None:  # Huber on each tag's whitened distance, held fixed within a round
            d = np.linalg.norm(_learned_residuals(P, learned, sigma_learned), axis=-1)
            sqrt_w_learned = np.sqrt(robust_weights(d, "huber", cfg.learned_f_scale))
            if learned_on is not None:
                sqrt_w_learned = sqrt_w_learned * learned_on
        x = least_squares(
            _residuals, x,
            args=(t, ranges, anchors, scale, offset, cfg, n_tags, sqrt_w, z_ground, learned, sqrt_w_learned,
                  sigma, sigma_learned, xy_road, motion, stitch),
            jac_sparsity=sparsity, method="trf", tr_solver="lsmr", max_nfev=cfg.max_nfev, x_scale="jac",
        ).x
    return x.reshape(T, n_tags, 3)


def _gated_cost(X, ranges, anchors, scale, offset, cfg: GOConfig) -> float:
    """Sum over the heard ranges of min(residual, gate)^2 in m^2: a truncated loss, so a range
    that a solution leaves out costs the same whatever its error (unweighted: every range's
    residual in metres)."""
    r = _range_residuals(X, ranges, anchors, scale, offset, 1.0)
    return float(np.minimum(r**2, cfg.outlier_gate**2).sum())


def _map_start(X, t, ranges, anchors, init, alternatives, scale, offset, cfg: GOConfig, ground, learned=None,
               rel_sigma=None, learned_sigma=None, dt_typical=None, stitch=None):
    """X, or the on-map solution from an alternative start that explains the ranges at least as
    well when X lies off the map (see ``GOConfig.map_start``); init, alternatives: this window's
    first start and further starts, (T, tags, 3) each."""
    off = lambda P: float(np.median(ground.distance(P[..., :2].reshape(-1, 2))))  # noqa: E731
    if off(X) <= cfg.map_start:
        return X
    best, best_cost = X, _gated_cost(X, ranges, anchors, scale, offset, cfg)
    for start in alternatives:
        if np.array_equal(start, init):
            continue  # mostly: without an anchor this window does not hear; adds nothing
        Y = solve_window(t, ranges, anchors, start, scale, offset, cfg, ground, learned, rel_sigma, learned_sigma,
                         dt_typical, stitch)
        if off(Y) <= cfg.map_near:
            cost = _gated_cost(Y, ranges, anchors, scale, offset, cfg)
            if cost <= best_cost:
                best, best_cost = Y, cost
    return best


def graph_optimize(t, ranges, anchors, init, scale=None, offset=None, cfg: GOConfig | None = None,
                   progress=None, ground=None, alternatives=None, learned=None, rel_sigma=None,
                   learned_sigma=None) -> np.ndarray:
    """Tag positions (T, tags, 3) from ranges (T, tags, A); init (T, tags, 3), e.g. from
    multilateration. Windows are solved in order, each starting from the previous one's overlap.
    ``ground``: the training positions (:class:`GroundMap`), for ``cfg.sigma_height``, ``cfg.sigma_road`` and
    ``cfg.map_start``; ``alternatives``: further starts (list of (T, tags, 3)) for
    ``cfg.map_start``; ``learned``: a learned model's tag positions (T, tags, 3) in the anchors'
    frame, NaN at steps it has none, for ``cfg.sigma_learned``; ``rel_sigma``: each range's sigma
    relative to ``cfg.sigma_range`` (T, tags, A), e.g. from :class:`uloc.baselines.ranging.RangeModel`
    (None: all 1); ``learned_sigma``: the learned prior's sigma (m) per step and tag (T, tags), in
    place of ``cfg.sigma_learned`` (e.g. from :func:`learned_sigma_from_head`)."""
    cfg = cfg or GOConfig()
    T = len(t)
    A = anchors.shape[0]
    scale = np.ones(A) if scale is None else np.asarray(scale, float)
    offset = np.zeros(A) if offset is None else np.asarray(offset, float)
    if cfg.map_start is not None and (cfg.outlier_gate is None or ground is None):
        raise ValueError("go.map_start needs go.outlier_gate and the training positions (ground map)")
    if learned is not None and learned.shape != init.shape:
        raise ValueError(f"learned positions {learned.shape} do not match the steps and tags {init.shape}")
    if rel_sigma is not None and (rel_sigma.shape != ranges.shape or not (rel_sigma[ranges > 0] > 0).all()):
        raise ValueError(f"rel_sigma must be positive where a range is heard, shape {ranges.shape}, "
                         f"got {rel_sigma.shape}")
    if learned_sigma is not None and (learned is None or learned_sigma.shape != init.shape[:2]
                                      or not (learned_sigma > 0).all()):
        raise ValueError(f"learned_sigma must be positive, one per step and tag {init.shape[:2]}, with the "
                         f"learned positions; got {getattr(learned_sigma, 'shape', None)}")
    if learned is not None and cfg.learned_smooth is not None:  # over the whole sequence, once
        learned = smooth_learned(learned, cfg.learned_smooth)
    if learned is not None and cfg.learned_jump is not None:  # without the learner's jumps
        learned = gate_learned(learned, cfg)
    out = init.astype(float).copy()
    dt_typical = float(np.median(np.diff(t))) if T >= 2 else None  # for cfg.motion_dt "time"
    step = max(cfg.window - cfg.overlap, 1)
    starts = list(range(0, max(T - cfg.overlap, 1), step))
    for i, s in enumerate(starts):
        e = min(s + cfg.window, T)
        prior = None if learned is None else learned[s:e]
        rel = None if rel_sigma is None else rel_sigma[s:e]
        sig = None if learned_sigma is None else learned_sigma[s:e]
        stitch = out[s:min(s + 2, e)].copy() if i > 0 and cfg.sigma_stitch is not None else None
        X = solve_window(t[s:e], ranges[s:e], anchors, out[s:e], scale, offset, cfg, ground, prior, rel, sig,
                         dt_typical, stitch)
        if cfg.map_start is not None and alternatives:
            X = _map_start(X, t[s:e], ranges[s:e], anchors, init[s:e], [a[s:e] for a in alternatives],
                           scale, offset, cfg, ground, prior, rel, sig, dt_typical, stitch)
        out[s:e] = X
        if progress is not None:
            progress(i + 1, len(starts))
    return out


def learned_sigma_from_head(std: np.ndarray, cfg: GOConfig) -> np.ndarray:
    """The learned prior's sigma per step and tag (T, tags) from a Gaussian head's per-axis stds
    (T, tags, 3; NaN where the learner has no estimate): ``cfg.sigma_learned`` times
    max(1, head / ``cfg.learned_sigma_ref``) ** ``cfg.learned_sigma_power``, head the root of the
    summed variances (a rotation does not change it, so the stds may be in the labels' frame).
    See ``GOConfig.learned_sigma_ref``."""
    if cfg.sigma_learned is None or cfg.learned_sigma_ref is None or not cfg.learned_sigma_ref > 0:
        raise ValueError("learned_sigma_from_head needs go.sigma_learned and go.learned_sigma_ref > 0")
    head = np.sqrt(np.sum(np.asarray(std, float) ** 2, axis=-1))
    factor = np.maximum(1.0, np.nan_to_num(head, nan=0.0) / cfg.learned_sigma_ref) ** cfg.learned_sigma_power
    return cfg.sigma_learned * factor


def path_directions(pos: np.ndarray, t: np.ndarray, min_speed: float = 0.5) -> np.ndarray:
    """A drive's direction in xy at each step (T, ..., 2; from positions (T, ..., 3) at times
    (T,)): the central difference's; NaN where it moves slower than min_speed m/s (standing, its
    heading unknown from its positions) and where the drive has one step."""
    pos, t = np.asarray(pos, float), np.asarray(t, float)
    if len(t) < 2:
        return np.full((*pos.shape[:-1], 2), np.nan)
    v = np.gradient(pos[..., :2], t, axis=0)
    with np.errstate(invalid="ignore"):
        slow = ~(np.linalg.norm(v, axis=-1) >= min_speed)
    v[slow] = np.nan
    return v


class GroundMap:
    """The prior map's ground height: z of the training position nearest in xy (tags' positions
    in the anchors' frame), so a tag's height can be tied to the terrain it drives on. Where the
    nearest training position is farther than ``max_distance`` m in xy the map says nothing (NaN:
    no height factor there), as the terrain off the map is unknown. With the training drives'
    directions it is also the map's paths, for the road prior (:meth:`road`)."""

    def __init__(self, positions: np.ndarray, max_distance: float | None = 10.0, max_points: int = 200_000,
                 directions: np.ndarray | None = None):
        """``directions``: the path's direction (xy, any length; NaN where unknown) at each
        position, for :meth:`road` (:func:`path_directions` gives the training drives' own)."""
        from scipy.spatial import cKDTree

        p = np.asarray(positions, float).reshape(-1, 3)
        d = np.full((len(p), 2), np.nan) if directions is None else np.asarray(directions, float).reshape(-1, 2)
        if len(d) != len(p):
            raise ValueError(f"GroundMap: {len(d)} directions for {len(p)} positions")
        keep = np.isfinite(p).all(axis=1)
        p, d = p[keep], d[keep]
        if len(p) == 0:
            raise ValueError("GroundMap: no training positions")
        if len(p) > max_points:  # 50 ms steps are dense: a regular subsample keeps the shape
            every = int(np.ceil(len(p) / max_points))
            p, d = p[::every], d[::every]
        self.tree, self.z = cKDTree(p[:, :2]), p[:, 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            unit = d / np.linalg.norm(d, axis=1, keepdims=True)
        self.normal = np.stack([-unit[:, 1], unit[:, 0]], 1)  # NaN where the direction is unknown
        self.max_distance = np.inf if max_distance is None else float(max_distance)

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        dist, idx = self.tree.query(np.asarray(xy, float))
        return np.where(dist <= self.max_distance, self.z[idx], np.nan)

    def road(self, xy: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
        """For points (M, 2): the nearest training position's xy (M, 2) and the unit normal of the
        path there (M, 2); NaN where it is farther than max_distance m or has no direction."""
        dist, idx = self.tree.query(np.asarray(xy, float))
        near = (dist <= max_distance)[:, None]
        return np.where(near, self.tree.data[idx], np.nan), np.where(near, self.normal[idx], np.nan)

    def distance(self, xy: np.ndarray) -> np.ndarray:
        """xy distance (M,) from points (M, 2) to the nearest training position (no gate)."""
        return self.tree.query(np.asarray(xy, float))[0]
