"""The factors of a GO window: one unit per kind of residual (ranges, priors), each owning its
options' use, its residuals, its Jacobian sparsity and what it holds fixed within a reweighting
round. The solver (:func:`uloc.baselines.go.solve_window`) only stacks them.

A factor is built for one window (:class:`uloc.baselines.go.GOWindow`) and a config; it says
whether it acts there (``active``), may refresh what it holds fixed at the start of each
reweighting round (``reweight``: robust weights, the ground height under the estimate, ...),
and returns its whitened residuals (``residuals``: one flat array per evaluation) and their
sparsity (``sparsity``: the unknowns each residual row touches). Unknowns are the window's tag
positions ``x = P.ravel()``, ``P`` (T, tags, 3); unknown ``(t * tags + k) * 3 + axis``.

A new prior is one subclass plus its options: name it in ``go.priors`` (``{<name>: {_target_:
<module.Class>, <option>: <value>, ...}}``) or pass the class to ``graph_optimize(priors=...)``;
its options arrive as keyword arguments. Built-in factors read their options from
:class:`uloc.baselines.go.GOConfig`; their order is the order of :data:`BUILT_IN`.
"""

from __future__ import annotations

import warnings

import numpy as np


def _rows(n_rows: int, width: int) -> np.ndarray:
    return np.repeat(np.arange(n_rows), width)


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


def range_residuals(P, ranges, anchors, scale, offset, sigma):
    """The heard ranges' residuals divided by ``sigma`` (m: a scalar, or one per heard range)."""
    heard = ranges > 0  # (T, tags, A)
    dist = np.linalg.norm(P[:, :, None, :] - anchors[None, None], axis=-1)  # (T, tags, A)
    return ((scale * dist + offset - ranges)[heard]) / sigma


def few_anchors(ranges, most: int) -> np.ndarray:
    """(T,): the steps at which no tag hears more than ``most`` anchors."""
    return (ranges > 0).sum(axis=-1).max(axis=1) <= most


def learned_steps(window, cfg) -> np.ndarray:
    """(T,): the steps of ``window`` at which the learned prior acts. Every step when
    ``learned_max_anchors`` is null; else those at which no tag hears more than that many anchors
    (the vehicle's position under-determined), and, with ``learned_check_anchors``, also those at
    which no tag hears more than that many where the learner agrees with the ranges: at every tag
    that hears one, the median |range residual| at the learner's estimate within ``outlier_gate``
    m. A few ranges can have two solutions (three anchors: a mirror across their plane); the
    check lets the learner pick the one it is near, and keeps it out where it is far from every
    solution (off its training map, tens of metres off). With ``learned_agree``, a step where a tag
    hears ranges that the learner's estimate misses by a median of more than that many metres has
    no prior: with one or two anchors heard, a learner tens of metres off would pull the track
    along their range circles (steps where no tag hears an anchor keep it)."""
    T = window.ranges.shape[0]
    if cfg.learned_max_anchors is None:
        return np.ones(T, bool)
    on = few_anchors(window.ranges, cfg.learned_max_anchors)
    check, agree_within = cfg.learned_check_anchors, cfg.learned_agree
    if (check is not None or agree_within is not None) and window.learned is not None:
        heard = window.ranges > 0  # (T, tags, A)
        dist = np.linalg.norm(window.learned[:, :, None, :] - window.anchors[None, None], axis=-1)
        r = np.where(heard, np.abs(window.scale * dist + window.offset - window.ranges), np.nan)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a tag that hears nothing: an all-NaN median
            med = np.nanmedian(r, axis=-1)  # (T, tags); NaN where the learner is unknown (its jumps)
        hears = heard.any(axis=-1)

        def agree(within: float) -> np.ndarray:  # (T,): every tag that hears a range agrees
            return (~hears | (med <= within)).all(axis=1)

        if check is not None:
            on = on | (few_anchors(window.ranges, check) & agree(cfg.outlier_gate) & hears.any(axis=1))
        if agree_within is not None:  # not where the learner contradicts the few ranges heard
            on = on & agree(agree_within)
    return on


class Factor:
    """A kind of residual of a GO window (see the module doc). ``refreshes``: whether
    :meth:`reweight` changes anything between rounds (then a plain least-squares problem still
    takes several rounds)."""

    refreshes = False

    def __init__(self, cfg, window, **options):
        self.cfg, self.w = cfg, window

    @classmethod
    def active(cls, cfg, window) -> bool:
        return True

    def reweight(self, P: np.ndarray, round_index: int, robust_rounds: int) -> None:
        """Called with the estimate at the start of each reweighting round (rounds at index >=
        ``robust_rounds`` are the outlier gate's)."""

    def residuals(self, P: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def sparsity(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols): residual row (0-based within this factor) and unknown of each nonzero."""
        raise NotImplementedError


class Ranges(Factor):
    """Each heard range to its anchor: ``scale * |p - a| + offset - range``, whitened by its
    sigma, with robust IRLS weights (``loss``, threshold ``f_scale`` sigmas), and in the outlier
    gate's rounds weight 0 beyond ``outlier_gate`` m."""

    refreshes = True

    def __init__(self, cfg, window, **options):
        super().__init__(cfg, window)
        self.sqrt_w = 1.0

    def reweight(self, P, round_index, robust_rounds):
        w, cfg = self.w, self.cfg
        r = range_residuals(P, w.ranges, w.anchors, w.scale, w.offset, w.sigma)
        weight = robust_weights(r, cfg.loss, cfg.f_scale)
        if round_index >= robust_rounds:  # the gate's rounds: residuals in metres
            weight = weight * (np.abs(r) * w.sigma <= cfg.outlier_gate)
        self.sqrt_w = np.sqrt(weight)

    def residuals(self, P):
        w = self.w
        return range_residuals(P, w.ranges, w.anchors, w.scale, w.offset, w.sigma) * self.sqrt_w

    def sparsity(self):
        w = self.w
        heard = np.argwhere(w.ranges > 0)  # (M, 3): t, tag, anchor, in the order of the residuals
        base = (heard[:, 0] * w.n_tags + heard[:, 1]) * 3
        return _rows(len(heard), 3), (base[:, None] + np.arange(3)).ravel()


class Height(Factor):
    """Each tag's z at the prior map's ground height under its current xy (``sigma_height`` m;
    the height held fixed within a round; no factor where the map says nothing)."""

    refreshes = True

    @classmethod
    def active(cls, cfg, window):
        return cfg.sigma_height is not None

    def reweight(self, P, round_index, robust_rounds):
        self.z = self.w.ground(P[..., :2].reshape(-1, 2)).reshape(self.w.T, self.w.n_tags)

    def residuals(self, P):
        on_map = np.isfinite(self.z)
        return np.where(on_map, (P[..., 2] - np.where(on_map, self.z, 0.0)) / self.cfg.sigma_height, 0.0).ravel()

    def sparsity(self):
        n = self.w.T * self.w.n_tags
        return np.arange(n), np.arange(n) * 3 + 2


class Learned(Factor):
    """Each tag's position tied to the learner's at that step (``sigma_learned`` m, or per step
    and tag from its head), with a Huber loss of ``learned_f_scale`` sigmas on the distance, at
    the steps of :func:`learned_steps`."""

    refreshes = True

    def __init__(self, cfg, window, **options):
        super().__init__(cfg, window)
        w = window
        self.sigma = cfg.sigma_learned if w.learned_sigma is None else np.asarray(w.learned_sigma, float)[..., None]
        self.on = None if cfg.learned_max_anchors is None else learned_steps(w, cfg)[:, None]

    @classmethod
    def active(cls, cfg, window):
        return cfg.sigma_learned is not None and window.learned is not None

    def _offsets(self, P):
        learned = self.w.learned
        known = np.isfinite(learned).all(axis=-1, keepdims=True)
        return np.where(known, (P - np.where(known, learned, 0.0)) / self.sigma, 0.0)

    def reweight(self, P, round_index, robust_rounds):
        d = np.linalg.norm(self._offsets(P), axis=-1)
        self.sqrt_w = np.sqrt(robust_weights(d, "huber", self.cfg.learned_f_scale))
        if self.on is not None:
            self.sqrt_w = self.sqrt_w * self.on

    def residuals(self, P):
        return (self._offsets(P) * self.sqrt_w[..., None]).ravel()

    def sparsity(self):
        n = self.w.T * self.w.n_tags * 3
        return np.arange(n), np.arange(n)


class Road(Factor):
    """Each tag's distance across the prior map's path (``sigma_road`` m): its xy offset from
    the nearest training position within ``road_near`` m along that path's normal, both held
    fixed within a round, at the steps where no tag hears more than ``road_max_anchors``."""

    refreshes = True

    def __init__(self, cfg, window, **options):
        super().__init__(cfg, window)
        w = window
        self.on = np.ones(w.T, bool) if cfg.road_max_anchors is None else few_anchors(w.ranges, cfg.road_max_anchors)

    @classmethod
    def active(cls, cfg, window):
        return cfg.sigma_road is not None

    def reweight(self, P, round_index, robust_rounds):
        w = self.w
        q, n = w.ground.road(P[..., :2].reshape(-1, 2), self.cfg.road_near)
        q, n = q.reshape(w.T, w.n_tags, 2), n.reshape(w.T, w.n_tags, 2)
        n[~self.on] = np.nan
        self.q, self.n = q, n

    def residuals(self, P):
        across = np.sum((P[..., :2] - np.nan_to_num(self.q)) * np.nan_to_num(self.n), axis=-1)  # 0 where n is NaN
        return (across / self.cfg.sigma_road).ravel()

    def sparsity(self):
        n = self.w.T * self.w.n_tags
        return _rows(n, 2), (np.arange(n)[:, None] * 3 + np.arange(2)).ravel()


def _stencil(T: int, n_tags: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Sparsity of a finite difference over ``width`` consecutive steps: one row per (first step,
    tag, axis), in the order the residuals are raveled."""
    first = np.arange(max(T - width + 1, 0))
    unknown = (first[:, None, None] * n_tags + np.arange(n_tags)[None, :, None]) * 3 + np.arange(3)  # (F, tags, 3)
    unknown = unknown.reshape(-1)
    cols = unknown[:, None] + np.arange(width)[None, :] * n_tags * 3
    return _rows(len(unknown), width), cols.ravel()


class Speed(Factor):
    """A zero-velocity prior per step pair (``sigma_speed`` m/s, weighted per step or per second:
    ``motion_dt``), which holds the position through outages instead of extrapolating."""

    @classmethod
    def active(cls, cfg, window):
        return cfg.sigma_speed is not None and window.T >= 2

    def residuals(self, P):
        w = self.w
        return ((P[1:] - P[:-1]) / w.dt[:, None, None] / self.cfg.sigma_speed * w.w_speed[:, None, None]).ravel()

    def sparsity(self):
        return _stencil(self.w.T, self.w.n_tags, 2)


class Lever(Factor):
    """The fixed distance between the two tags (``lever`` m, ``sigma_lever``)."""

    @classmethod
    def active(cls, cfg, window):
        return window.n_tags == 2 and cfg.lever is not None

    def residuals(self, P):
        return (np.linalg.norm(P[:, 0] - P[:, 1], axis=-1) - self.cfg.lever) / self.cfg.sigma_lever

    def sparsity(self):
        T = self.w.T
        return _rows(T, 6), (np.arange(T)[:, None] * 6 + np.arange(6)).ravel()


class ConstantVelocity(Factor):
    """The constant-velocity motion prior: second differences over the step times
    (``sigma_acc`` m/s², weighted per step or per second: ``motion_dt``)."""

    @classmethod
    def active(cls, cfg, window):
        return window.T >= 3

    def residuals(self, P):
        w = self.w
        dt = w.dt
        v1 = (P[1:-1] - P[:-2]) / dt[:-1, None, None]
        v2 = (P[2:] - P[1:-1]) / dt[1:, None, None]
        acc = (v2 - v1) / (0.5 * (dt[:-1] + dt[1:]))[:, None, None]
        return (acc / self.cfg.sigma_acc * w.w_acc[:, None, None]).ravel()

    def sparsity(self):
        return _stencil(self.w.T, self.w.n_tags, 3)


class Stitch(Factor):
    """The window's first steps tied to the previous window's solution there (``sigma_stitch``
    m), so a window goes on from where the last one ended."""

    @classmethod
    def active(cls, cfg, window):
        return window.stitch is not None

    def residuals(self, P):
        return ((P[: len(self.w.stitch)] - self.w.stitch) / self.cfg.sigma_stitch).ravel()

    def sparsity(self):
        n = len(self.w.stitch) * self.w.n_tags * 3
        return np.arange(n), np.arange(n)


#: the built-in factors, in the order their residuals are stacked
BUILT_IN = (Ranges, Height, Learned, Road, Speed, Lever, ConstantVelocity, Stitch)
