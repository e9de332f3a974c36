"""GO on GTSAM (``go.backend=gtsam``): the same factor graph as the scipy back end, solved by
GTSAM's Levenberg-Marquardt over the same sliding windows (with the stitch and the map start).

Every factor is one of GTSAM's own, so no Python runs per factor inside the solver (a Python
``CustomFactor`` costs ~300x: docs/gtsam.md in the shared docs):

- ranges (``go.gtsam_ranges``): ``fixed``, a ``PseudorangeFactor`` from a tag's position key to
  its anchor's known position with the step's clock key pinned at zero (so the pseudorange is the
  range, and no key is shared by every step), or ``anchor_keys``, a ``RangeFactor3`` between the
  position key and its anchor's key (held by ``NonlinearEqualityPoint3``); measured ``(range -
  offset) / scale`` with sigma ``sigma / scale``, the robust loss as GTSAM's own m-estimator
  (``noiseModel.Robust``: Huber or Cauchy with threshold ``f_scale`` sigmas); the outlier gate's
  rounds leave out the ranges whose residual at the last solution exceeds ``outlier_gate`` m (a
  redescending stage);
- the lever: ``RangeFactor3`` between the two tags' keys;
- the learned prior and the stitch: ``PriorFactorPoint3`` (the learned one with a Huber loss of
  ``learned_f_scale`` sigmas on its whitened distance);
- the zero-velocity prior: ``BetweenFactorPoint3`` with a zero measurement;
- the constant-velocity prior (second differences over three keys), the height and road priors
  (linear in the positions once their map values are held for a round): ``JacobianFactor`` in a
  ``LinearContainerFactor`` linearized at zero, which is exact for a linear residual.

The height and road priors hold the map's values under the estimate fixed within a round, as in
the scipy back end, so GO takes ``irls_iters`` rounds when one of them is on (otherwise one, the
m-estimators reweighting inside the solver), then ``gate_iters`` gated rounds. Further priors
(``go.priors``) are scipy-only: a factor unit has no GTSAM form.
"""

from __future__ import annotations

import functools

import numpy as np

from uloc.baselines.factors import few_anchors, learned_steps, range_residuals

try:  # an optional dependency of this back end only
    import gtsam
except ImportError:  # pragma: no cover - reported when the back end is chosen
    gtsam = None


def available() -> bool:
    return gtsam is not None


def key(i: int) -> int:
    """The key of tag position ``i`` (step * tags + tag)."""
    return gtsam.symbol("x", i)


def anchor_key(a: int) -> int:
    return gtsam.symbol("a", a)


def clock_key(i: int) -> int:
    """The clock key of step (or row) ``i`` of a graph whose ranges go to fixed anchors."""
    return gtsam.symbol("c", i)


def bias_key(a: int) -> int:
    """Anchor ``a``'s range bias as a clock key (s; online GO with ``go.online_anchor_bias``)."""
    return gtsam.symbol("b", a)


#: a PseudorangeFactor's residual is range + c * clock - measured: its clock (s) times this is a
#: range bias in metres
SPEED_OF_LIGHT = 299_792_458.0


# a clock key pinned at zero: 1e-12 s is 0.3 mm of range (a PseudorangeFactor's clock is in s)
CLOCK_PIN = None if gtsam is None else gtsam.noiseModel.Isotropic.Sigma(1, 1e-12)


@functools.lru_cache(maxsize=16)
def _m_estimator(loss: str, k: float):
    """One m-estimator object per (loss, threshold), shared by the noise models (they only read it)."""
    return (gtsam.noiseModel.mEstimator.Huber if loss == "huber" else gtsam.noiseModel.mEstimator.Cauchy).Create(k)


def robust(base, loss: str, k: float):
    """``base`` with the range factors' m-estimator (``go.loss``: huber | cauchy, threshold ``k``
    sigmas; linear: ``base`` itself)."""
    if loss in ("huber", "cauchy"):
        return gtsam.noiseModel.Robust.Create(_m_estimator(loss, float(k)), base)
    return base


def linear(jf, zero: gtsam.Values):
    """A linear residual as a nonlinear factor: ``jf`` in a ``LinearContainerFactor`` linearized at
    ``zero`` (zeros for its keys), which is exact for a residual linear in the positions."""
    return gtsam.LinearContainerFactor(jf, zero)


def constant_velocity(keys3, dt0: float, dt1: float, weight: float, sigma_acc: float, zero: gtsam.Values):
    """The constant-velocity prior over three consecutive positions of one tag (the steps dt0 and
    dt1 apart), whitened: the second difference over the mean step, times ``weight / sigma_acc``."""
    c = weight / (sigma_acc * 0.5 * (dt0 + dt1))
    eye = np.eye(3)
    jf = gtsam.JacobianFactor(keys3[0], c / dt0 * eye, keys3[1], -c * (1 / dt0 + 1 / dt1) * eye, keys3[2],
                              c / dt1 * eye, np.zeros(3), gtsam.noiseModel.Unit.Create(3))
    return linear(jf, zero)


def height(k: int, z: float, sigma: float, zero: gtsam.Values):
    """A tag's z tied to the prior map's ground height ``z`` (``sigma`` m)."""
    jf = gtsam.JacobianFactor(k, np.array([[0.0, 0.0, 1.0 / sigma]]), np.array([z / sigma]),
                              gtsam.noiseModel.Unit.Create(1))
    return linear(jf, zero)


def road(k: int, q: np.ndarray, n: np.ndarray, sigma: float, zero: gtsam.Values):
    """A tag's xy offset across the prior map's path (``sigma`` m): along the path's unit normal
    ``n`` (2,) from the nearest training position ``q`` (2,)."""
    jf = gtsam.JacobianFactor(k, np.array([[n[0], n[1], 0.0]]) / sigma, np.array([float(n @ q) / sigma]),
                              gtsam.noiseModel.Unit.Create(1))
    return linear(jf, zero)


def apart(P: np.ndarray, lever: float | None) -> np.ndarray:
    """Tag positions (..., tags, 3) with the second tag moved ``lever`` m along x wherever the two
    coincide: a range factor between coinciding points has no direction (its Jacobian is 0/0)."""
    P = np.array(P, float)
    if P.shape[-2] == 2:
        same = np.linalg.norm(P[..., 0, :] - P[..., 1, :], axis=-1) < 1e-6
        P[same, 1, 0] += lever or 0.8
    return P


class _Graph:
    """The factors of one window that stay the same in every round (motion, lever, stitch,
    learned prior, anchors), built once; :meth:`round_graph` adds the ranges and the map priors
    of a round."""

    def __init__(self, window, cfg):
        self.w, self.cfg = window, cfg
        T, n = window.T, window.n_tags
        self.T, self.n = T, n
        # the position keys once, as Python ints (self.keys[t][k]): GTSAM's calls take them as they are
        self.keys = [[key(t * n + k) for k in range(n)] for t in range(T)]
        self.flat_keys = [k for row in self.keys for k in row]
        self.clock_keys = [clock_key(t) for t in range(T)]
        static = gtsam.NonlinearFactorGraph()
        zero = gtsam.Values()
        for k in self.flat_keys:
            zero.insert(k, np.zeros(3))
        self.zero = zero
        self.fixed = cfg.gtsam_ranges == "fixed"
        if self.fixed:  # a pinned clock key per step: pseudoranges to the known anchors are ranges
            for t in range(T):
                static.add(gtsam.PriorFactorDouble(self.clock_keys[t], 0.0, CLOCK_PIN))
        else:
            for a, anchor in enumerate(window.anchors):
                static.add(gtsam.NonlinearEqualityPoint3(anchor_key(a), np.asarray(anchor, float)))
        if n == 2 and cfg.lever is not None:
            lever = gtsam.noiseModel.Isotropic.Sigma(1, cfg.sigma_lever)
            for t in range(T):
                static.add(gtsam.RangeFactor3(self.keys[t][0], self.keys[t][1], cfg.lever, lever))
        dt = window.dt
        if cfg.sigma_speed is not None and T >= 2:
            for t in range(T - 1):
                noise = gtsam.noiseModel.Isotropic.Sigma(3, cfg.sigma_speed * dt[t] / window.w_speed[t])
                for k in range(n):
                    static.add(gtsam.BetweenFactorPoint3(self.keys[t][k], self.keys[t + 1][k],
                                                         np.zeros(3), noise))
        if T >= 3:  # the constant-velocity prior's second differences
            for t in range(T - 2):
                for k in range(n):
                    keys3 = [self.keys[t + j][k] for j in range(3)]
                    static.add(constant_velocity(keys3, dt[t], dt[t + 1], window.w_acc[t], cfg.sigma_acc, zero))
        if window.stitch is not None:
            noise = gtsam.noiseModel.Isotropic.Sigma(3, cfg.sigma_stitch)
            for t in range(len(window.stitch)):
                for k in range(n):
                    static.add(gtsam.PriorFactorPoint3(self.keys[t][k], np.asarray(window.stitch[t, k]), noise))
        if window.learned is not None and cfg.sigma_learned is not None:
            on = learned_steps(window, cfg)
            sigma = np.broadcast_to(cfg.sigma_learned if window.learned_sigma is None
                                    else np.asarray(window.learned_sigma, float), (T, n))
            huber = gtsam.noiseModel.mEstimator.Huber.Create(cfg.learned_f_scale)
            for t in np.flatnonzero(on):
                for k in range(n):
                    p = window.learned[t, k]
                    if np.isfinite(p).all():
                        noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(3, sigma[t, k]))
                        static.add(gtsam.PriorFactorPoint3(self.keys[t][k], np.asarray(p, float), noise))
        self.static = static
        # the ranges: (step, tag, anchor) of each heard one, its measurement and sigma
        heard = np.argwhere(window.ranges > 0)
        a = heard[:, 2]
        self.heard = heard
        self.measured = (window.ranges[heard[:, 0], heard[:, 1], a] - window.offset[a]) / window.scale[a]
        self.sigma = np.broadcast_to(window.sigma, (len(heard),)) / window.scale[a]
        # each range's factor built once (its noise model included: most of the cost), so that a
        # gated round adds the kept ones' objects instead of building them again
        self.range_factors = self._range_factors()
        self.all_ranges = self._ranges(np.ones(len(heard), bool))

    def _range_factors(self) -> list:
        """The factor of every heard range, in ``self.heard``'s order."""
        cfg, factors = self.cfg, []
        for (t, k, a), z, s in zip(self.heard, self.measured, self.sigma, strict=True):
            noise = robust(gtsam.noiseModel.Isotropic.Sigma(1, float(s)), cfg.loss, cfg.f_scale)
            if self.fixed:
                factors.append(gtsam.PseudorangeFactor(self.keys[t][k], self.clock_keys[t], float(z),
                                                       self.w.anchors[a], 0.0, noise))
            else:
                factors.append(gtsam.RangeFactor3(self.keys[t][k], anchor_key(int(a)), float(z), noise))
        return factors

    def _ranges(self, keep: np.ndarray) -> gtsam.NonlinearFactorGraph:
        """The range factors where ``keep`` (a mask over the heard ranges), in their order."""
        graph = gtsam.NonlinearFactorGraph()
        for i in np.flatnonzero(keep):
            graph.add(self.range_factors[i])
        return graph

    def round_graph(self, P: np.ndarray, gate: bool) -> gtsam.NonlinearFactorGraph:
        """This round's graph: the static factors, the ranges (without those the gate removes at
        ``P``), and the height / road priors at ``P``'s map values."""
        w, cfg = self.w, self.cfg
        graph = gtsam.NonlinearFactorGraph(self.static)
        if gate:  # residuals in metres at the last solution
            r = range_residuals(P, w.ranges, w.anchors, w.scale, w.offset, 1.0)
            graph.push_back(self._ranges(np.abs(r) <= cfg.outlier_gate))
        else:
            graph.push_back(self.all_ranges)
        if cfg.sigma_height is not None:
            z_ground = w.ground(P[..., :2].reshape(-1, 2)).reshape(self.T, self.n)
            for t, k in np.argwhere(np.isfinite(z_ground)):
                graph.add(height(self.keys[t][k], z_ground[t, k], cfg.sigma_height, self.zero))
        if cfg.sigma_road is not None:
            on = np.ones(self.T, bool) if cfg.road_max_anchors is None else few_anchors(w.ranges, cfg.road_max_anchors)
            q, n = w.ground.road(P[..., :2].reshape(-1, 2), cfg.road_near)
            q, n = q.reshape(self.T, self.n, 2), n.reshape(self.T, self.n, 2)
            for t, k in np.argwhere(on[:, None] & np.isfinite(n).all(axis=-1)):
                graph.add(road(self.keys[t][k], q[t, k], n[t, k], cfg.sigma_road, self.zero))
        return graph

    def values(self, P: np.ndarray) -> gtsam.Values:
        values = gtsam.Values()
        flat = apart(P, self.cfg.lever).reshape(-1, 3)
        for k, p in zip(self.flat_keys, flat, strict=True):
            values.insert(k, p)
        if self.fixed:
            for k in self.clock_keys:
                values.insert(k, 0.0)
        else:
            for a, anchor in enumerate(self.w.anchors):
                values.insert(anchor_key(a), np.asarray(anchor, float))
        return values

    def positions(self, values: gtsam.Values) -> np.ndarray:
        """The tag positions (T, tags, 3) of ``values``: its Point3s in key order, the anchor keys
        ('a') before the positions ('x')."""
        points = gtsam.utilities.extractPoint3(values)
        return points[len(points) - self.T * self.n:].reshape(self.T, self.n, 3)


def unchanged(start: gtsam.Values, values: gtsam.Values) -> bool:
    """Whether a solve returned its start bit for bit (``Values.equals`` with a zero tolerance
    is false even then)."""
    return not np.any(start.localCoordinates(values).vector())


def solve_window(window, x0: np.ndarray, cfg, priors=()) -> np.ndarray:
    """One window's tag positions (T, tags, 3) from the start ``x0``, on GTSAM (see the module
    doc); the counterpart of :func:`uloc.baselines.go.solve_window`."""
    if gtsam is None:
        raise ImportError("go.backend=gtsam needs the gtsam package (pip install gtsam)")
    if priors:
        names = ", ".join(cls.__name__ for cls, _ in priors)
        raise ValueError(f"go.backend=gtsam: the further priors ({names}) have no GTSAM form; use go.backend=scipy")
    if (cfg.sigma_height is not None or cfg.sigma_road is not None) and window.ground is None:
        raise ValueError("go.sigma_height and go.sigma_road need the training positions (ground map)")
    graph = getattr(window, "gtsam_graph", None)  # a window solved again from another start (map start)
    if graph is None:
        graph = window.gtsam_graph = _Graph(window, cfg)
    rounds = cfg.irls_iters if (cfg.sigma_height is not None or cfg.sigma_road is not None) else 1
    gate_rounds = 0 if cfg.outlier_gate is None else cfg.gate_iters
    P = np.asarray(x0, float).reshape(window.T, window.n_tags, 3)
    values = graph.values(P)
    still = None  # the kind of the last round (gated or not) if its solver left its start as it was
    for i in range(rounds + gate_rounds):
        gate = i >= rounds
        if still == gate:
            # a round's graph is a function of its kind and its start (the map values, the gate's
            # choice at P): this one would be the last one's again, from the same start, which its
            # solver already left unchanged, so the result is exactly the start (docs/experiments.md)
            continue
        if i and not np.array_equal(apart(P, cfg.lever), P):  # a round's solution starts the next
            values = graph.values(P)
        round_graph = graph.round_graph(P, gate=gate)
        params = (gtsam.LevenbergMarquardtParams.CeresDefaults() if cfg.gtsam_damping == "ceres"
                  else gtsam.LevenbergMarquardtParams())
        params.setMaxIterations(cfg.max_nfev)
        params.setRelativeErrorTol(cfg.gtsam_tol)
        params.setAbsoluteErrorTol(1e-10)
        start = values
        values = gtsam.LevenbergMarquardtOptimizer(round_graph, values, params).optimize()
        still = gate if unchanged(start, values) else None
        P = graph.positions(values)
    return P
