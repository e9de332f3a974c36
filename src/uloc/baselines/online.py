"""GO online (``go.mode=online``): GTSAM's incremental fixed-lag smoother fed one row at a time.

Each row adds its factors and its tag keys to an ``IncrementalFixedLagSmoother`` (iSAM2 over the
last ``go.online_lag`` seconds; older keys are marginalized out), and the estimate of the row's
own keys right after the update is the row's position, available as it arrives (causal). The
factors are those of the batch graph (:mod:`uloc.baselines.gtsam_backend`), built per row:

- the row's ranges (``RangeFactor3`` to the anchor keys, the robust loss; with a place model,
  each range's sigma from the place the row is predicted at), less those that
  disagree with the motion prediction by more than ``go.outlier_gate`` m once the track holds
  (a predictive gate: the online counterpart of the gate rounds); with ``go.online_gate_growth``
  also where it does not, against the prediction or the last estimate, at ``go.outlier_gate``
  plus that many m/s times the seconds since the geometry last held a track (a range hundreds
  of metres long from the one anchor heard would otherwise pull a fresh track after it);
- the lever and the constant-velocity prior to the previous rows (per second with
  ``go.motion_dt=time``), the height prior at the predicted position (and with ``go.sigma_road``
  the road prior there, at the rows where no tag hears more than ``go.road_max_anchors``
  anchors); the zero-velocity prior
  only at rows where no tag hears three anchors: in a causal estimate it would otherwise hold
  every moving row back towards the previous one (on simulated data at 3 m/s, 0.85 m against
  0.26 m without it), while through an outage it still holds the position instead of
  extrapolating; with ``go.online_speed_prior=unlearned`` not at the rows where the learned
  prior acts either, where the learner carries the motion;
- the learned prior where no tag hears more than ``go.learned_max_anchors`` anchors, without
  the learner's jumps (causal: past rows only): from the track's prediction plus the learner's
  running offset from the track (``go.online_jump=track``), or from the learner's own last rows
  (``learner``; :meth:`OnlineGO._learned_ok`).

Every row also feeds the anchor monitor (:class:`~uloc.baselines.health.AnchorMonitor`, kept
across restarts): which anchors look dead or biased; with ``go.online_bias_correction`` the
ranges of an anchor flagged biased enter the graph less its bias estimate.

With ``go.gtsam_ranges=anchor_keys`` the anchors are keys held by ``NonlinearEqualityPoint3``
whose timestamps are renewed each row, so the smoother never marginalizes them, and every row's
range factors share these keys. With ``fixed`` (the default) a range is a ``PseudorangeFactor``
to the anchor's known position with a clock key of its row pinned at zero (a prior of 1e-12 s,
0.3 mm of range): the same residual, and no key shared across rows (as accurate on the spatial
hold-out; iSAM2's update takes as long in the localizer: docs/experiments.md). With
``go.online_anchor_bias`` (``fixed`` only) the clock key of a range of anchor a is instead a key
of that anchor, under a zero-mean prior and never marginalized: the smoother estimates a constant
range bias per anchor (:meth:`OnlineGO.anchor_bias`), from the ranges of the tags that hear at
least ``go.online_anchor_bias_from`` anchors at the row; the other ranges enter less the current
estimates. Off, and in no recipe: on the spatial hold-out it made the clean drives worse
(docs/experiments.md).

The map start online (``go.online_map_start``, :meth:`OnlineGO._map_start`): over a track's first
seconds, a track off the map with at least three anchors heard has its last rows solved again as
a batch window from the batch map start's alternatives, and an on-map solution that explains them
at least as well starts a new track (a multipath range can put a first fix off every path, where
the robust loss and the gate then hold it).

Restarts: a row whose update fails (GTSAM's fixed-lag smoother has known marginalization
failures), a track that lost every anchor for longer than ``go.online_reset`` seconds, and a lost
track (``go.online_lost``, off by default: two anchors' ranges far shorter than the track allows;
docs/experiments.md has why it is off) start a new
smoother from the row's own estimate (multilateration with >= 3 anchors, else the learner's,
no longer checked for jumps against the old track, else the last position); each restart is
counted.
"""

from __future__ import annotations

import dataclasses
import logging
from collections import deque

import numpy as np

from uloc.baselines.estimate import Starts
from uloc.baselines.factors import range_residuals
from uloc.baselines.geometry import multilaterate
from uloc.baselines.go import GOProblem, map_start_solution
from uloc.baselines.gtsam_backend import (
    CLOCK_PIN,
    SPEED_OF_LIGHT,
    anchor_key,
    apart,
    bias_key,
    clock_key,
    constant_velocity,
    height,
    key,
    road,
    robust,
)
from uloc.baselines.health import AnchorMonitor

log = logging.getLogger("uloc")

try:
    import gtsam
except ImportError:  # pragma: no cover
    gtsam = None


def _zeros(keys) -> gtsam.Values:
    """The linearization point of a linear factor on ``keys``: zeros (exact for it)."""
    values = gtsam.Values()
    for k in keys:
        values.insert(k, np.zeros(3))
    return values


class OnlineGO:
    """Causal GO: :meth:`update` takes one row (its time, ranges (tags, A), optional relative
    sigmas and the learner's positions (tags, 3) for it) and returns the tags' positions
    (tags, 3) at that row, in the anchors' frame. ``smoothed(lag)`` returns the estimate of the
    row ``lag`` rows back, refined by the rows since."""

    def __init__(self, anchors, cfg, n_tags: int = 2, scale=None, offset=None, ground=None, dt_typical: float = 0.05,
                 place=None):
        if gtsam is None:
            raise ImportError("go.mode=online needs the gtsam package (pip install gtsam)")
        if cfg.online_map_start is not None and ground is None:  # as the batch map start
            raise ValueError("go.online_map_start needs the training positions (ground map)")
        self.cfg, self.n = cfg, n_tags
        self.anchors = np.asarray(anchors, float)
        A = len(self.anchors)
        self.scale = np.ones(A) if scale is None else np.asarray(scale, float)
        self.offset = np.zeros(A) if offset is None else np.asarray(offset, float)
        self.ground, self.dt_typical = ground, float(dt_typical)
        self.place = place  # a PlaceModel: each range's sigma from where the tag is predicted to be
        self.place_found = self.place_total = 0  # heard ranges given a place sigma, of all heard
        self.restarts = 0
        self.rows = 0  # rows seen
        # the learner's offsets from the track over the last 2 learned_jump_window + 1 rows where it
        # was asked: a ring buffer (a median needs no order; no stacking of small arrays per row)
        self._offsets = np.full((2 * cfg.learned_jump_window + 1, n_tags, 3), np.nan)
        self._n_offsets = 0
        # go.online_jump=learner: the learner's own last rows (positions, times), kept across tracks
        self._own = np.full((cfg.online_jump_rows, n_tags, 3), np.nan)
        self._own_t = np.full(cfg.online_jump_rows, np.nan)
        self._n_own = 0
        self._history: deque = deque(maxlen=max(int(cfg.online_keep), 3))  # (row, t, positions)
        # which anchors look dead or biased, over the whole drive (a new track keeps it)
        self.monitor = AnchorMonitor(self.anchors, place)
        self._bias = np.zeros(A)  # the anchors' range biases (m) at the end of the last track (online_anchor_bias)
        self._bias_now = self._bias  # and after the last row's update
        self._resume = None  # where a new track from the online map start begins: [(t, positions)] x 2
        self._held_t: float | None = None  # when the geometry last held a track (kept across tracks)
        self.map_starts = 0  # tracks moved by the online map start
        self._start()

    # -- the smoother ---------------------------------------------------------------------
    def _start(self):
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.01)
        params.relinearizeSkip = int(self.cfg.online_relinearize_skip)
        if getattr(self, "smoother", None) is not None and self.cfg.online_anchor_bias is not None:
            self._bias = self.anchor_bias()  # a new track starts from the biases the last one reached
        self.smoother = gtsam.IncrementalFixedLagSmoother(float(self.cfg.online_lag), params)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if self.cfg.gtsam_ranges == "anchor_keys":
            for a, p in enumerate(self.anchors):
                graph.add(gtsam.NonlinearEqualityPoint3(anchor_key(a), p))
                values.insert(anchor_key(a), p)
        if self.cfg.online_anchor_bias is not None:  # each anchor's bias: a clock key (s) under a zero-mean prior
            prior = gtsam.noiseModel.Isotropic.Sigma(1, self.cfg.online_anchor_bias / SPEED_OF_LIGHT)
            for a in range(len(self.anchors)):
                graph.add(gtsam.PriorFactorDouble(bias_key(a), 0.0, prior))
                values.insert(bias_key(a), float(self._bias[a] / SPEED_OF_LIGHT))
            self._bias_now = self._bias.copy()
        self._pending = (graph, values)
        self._n_offsets = 0  # the learner's offsets from the track that ended
        self._track: list[int] = []  # the rows (key bases) in the current smoother, oldest first
        self._held = 0  # rows in a row with the track held by geometry (>= 3 anchors)
        self._since_heard = 0.0
        # the online map start: the track's last rows as they entered the graph (t, ranges, relative
        # sigmas, the learner's positions or NaN), when the track began, when it was last checked
        self._rows = deque(maxlen=int(self.cfg.online_map_start_rows))
        self._track_t0: float | None = None
        self._map_checked = -np.inf

    def _predict(self, t: float) -> np.ndarray | None:
        """The tags' positions at ``t`` by constant velocity from the current track's last two
        rows; the last position where that track has one row; None where it has none."""
        if not self._track:
            return None
        _, t1, p1 = self._history[-1]
        if len(self._track) < 2:
            return p1
        _, t0, p0 = self._history[-2]
        if t1 - t0 <= 0:
            return p1
        return p1 + (p1 - p0) * min((t - t1) / (t1 - t0), 5.0)

    def _start_point(self, ranges, learned, predicted) -> np.ndarray:
        """A new track's first positions: multilateration with >= 3 anchors, else the learner's,
        else the prediction, else the anchors' centroid in xy at the prior map's height there (or
        z = 0, multilateration's start: anchors at similar heights leave z's sign to the start)."""
        out, solved = np.empty((self.n, 3)), np.zeros(self.n, bool)
        for k in range(self.n):
            p, ok = multilaterate(ranges[None, k], self.anchors, self.scale, self.offset)
            if ok[0]:
                out[k] = p[0]
            elif learned is not None and np.isfinite(learned[k]).all():
                out[k] = learned[k]
            elif predicted is not None:
                out[k] = predicted[k]
            else:
                xy = self.anchors[:, :2].mean(axis=0)
                z = self.ground(xy[None])[0] if self.ground is not None else np.nan
                out[k] = [xy[0], xy[1], z if np.isfinite(z) else 0.0]
            solved[k] = ok[0]
        return self._agreed(out, solved, ranges)

    def _agreed(self, out: np.ndarray, solved: np.ndarray, ranges: np.ndarray) -> np.ndarray:
        """The tags' start positions, with every tag at the multilaterated start that fits all
        tags' ranges best (the median |residual| over every heard range) where two multilaterated
        starts lie farther apart than the lever allows (5 m): the tags ride on one vehicle, and one
        tag's multilateration can run through an NLOS range while another's holds. Left apart, the
        lever drags the tags together through the smoother's first Gauss-Newton steps, which can
        throw a tag hundreds of metres off for the first rows."""
        if self.n < 2 or solved.sum() < 2:
            return out
        candidates = np.flatnonzero(solved)
        if max(np.linalg.norm(out[i] - out[j]) for i in candidates for j in candidates) <= 5.0:
            return out
        fit = [np.median(np.abs(range_residuals(np.repeat(out[k][None, None], self.n, axis=1), ranges[None],
                                                self.anchors, self.scale, self.offset, 1.0)))
               for k in candidates]
        return np.repeat(out[candidates[int(np.argmin(fit))]][None], self.n, axis=0)

    def _learned_ok(self, learned, predicted, t: float) -> np.ndarray | None:
        """The learner's positions less its jumps, or None. A jump: the learner farther than
        ``go.learned_jump`` m from where its recent rows put it. With ``go.online_jump=track``:
        from the predicted position plus the running median of its offset from the track over the
        last ``2 go.learned_jump_window + 1`` rows where it was asked. (The batch rule's running
        median of the learner itself, made causal, would lag behind a moving vehicle by half its
        window: at 10 m/s, 40 m.) A track held back while the vehicle drives on then drops every
        later learner row, and cannot catch up. With ``learner``: from the median of the learner's
        own last ``go.online_jump_rows`` rows, the tolerance grown by ``go.online_jump_speed`` m/s
        times the time since their median row (the lag a short median leaves), so the check never
        depends on the track: it drops the learner's spikes, not a learner the track fell behind."""
        if learned is None:
            return None
        learned = np.asarray(learned, float)
        if self.cfg.learned_jump is None:
            return learned
        if self.cfg.online_jump == "learner":
            if self._n_own < 3:
                return learned
            m = min(self._n_own, len(self._own))
            own = self._own[:m]
            known = np.isfinite(own).all(axis=-1)  # (m, tags): the rows where the learner placed the tag
            reference = np.full((self.n, 3), np.nan)
            for k in np.flatnonzero(known.any(axis=0)):  # np.median per tag: np.nanmedian costs ~1 ms here
                reference[k] = np.median(own[known[:, k], k], axis=0)
            tolerance = self.cfg.learned_jump + self.cfg.online_jump_speed * max(t - float(np.median(self._own_t[:m])), 0.0)
            out = learned.copy()
            with np.errstate(invalid="ignore"):  # a tag without a reference is never a jump
                out[np.linalg.norm(learned - reference, axis=-1) > tolerance] = np.nan
            return out
        if self._n_offsets < 3 or predicted is None:
            return learned
        past = self._offsets[:min(self._n_offsets, len(self._offsets))]
        known = np.isfinite(past).all(axis=(1, 2))  # the rows with every tag's offset
        if not known.any():
            return learned
        reference = predicted + np.median(past[known], axis=0)
        out = learned.copy()
        with np.errstate(invalid="ignore"):
            out[np.linalg.norm(learned - reference, axis=-1) > self.cfg.learned_jump] = np.nan
        return out

    def _lost(self, ranges, heard) -> bool:
        """Whether the track is lost: it has held for 20 rows, and the heard ranges of two anchors
        that the monitor does not flag are shorter than the distances from the track's last
        position to these anchors by more than ``go.online_lost`` m. Multipath and NLOS only
        lengthen a UWB range, so ranges that much too short say that the tag is not where the
        track is (e.g. after a stretch of one anchor where the track fell behind), however the
        robust loss would weigh them. Two anchors: the real data has ranges from one anchor that
        read far too short, one value over seconds. The last position, not the constant-velocity
        prediction: a new track's first rows can move by metres per row, and their extrapolation
        would call it lost at once."""
        if self.cfg.online_lost is None or len(self._track) < 20 or not heard.any():
            return False
        k, a = np.nonzero(heard)
        if self.monitor.suspects:  # a biased anchor's short ranges are its bias
            ok = ~np.isin(a, list(self.monitor.suspects))
            k, a = k[ok], a[ok]
        measured = (ranges[k, a] - self.offset[a]) / self.scale[a]
        short = np.linalg.norm(self._history[-1][2][k] - self.anchors[a], axis=-1) - measured
        return len(np.unique(a[short > self.cfg.online_lost])) >= 2

    def update(self, t: float, ranges: np.ndarray, learned=None, rel_sigma: np.ndarray | None = None) -> np.ndarray:
        """The row's tag positions (tags, 3). ``learned``: the learner's positions (tags, 3) for
        this row, or a function that gives them (called only where they are used: with
        ``go.online_learner=prior`` at the rows where the learned prior acts), or None."""
        cfg, n = self.cfg, self.n
        ranges = np.asarray(ranges, float)
        heard = ranges > 0
        observed = np.where(heard, (ranges - self.offset) / self.scale, 0.0)  # as distances, for the monitor
        if cfg.online_bias_correction and self.monitor.suspects:
            bias, ranges = self.monitor.bias(), ranges.copy()
            for a in self.monitor.suspects:  # the ranges of an anchor flagged biased, less its bias
                ranges[:, a] = np.where(heard[:, a], np.maximum(ranges[:, a] - bias[a] * self.scale[a], 1e-3), 0.0)
        most = int(heard.sum(axis=-1).max())
        few = cfg.learned_max_anchors is None or most <= cfg.learned_max_anchors
        predicted = self._predict(t)
        last_t = self._history[-1][1] if self._history else None
        silent = self._since_heard + (0.0 if last_t is None else t - last_t)  # s since a range was heard
        if self._track and ((most > 0 and silent > cfg.online_reset)  # anchors back after a long outage,
                            or self._lost(ranges, heard)):  # or ranges the track cannot hold:
            self.restarts += 1                                          # a new track from this row, where
            self._start()                                               # the learner is not jump-checked
        self._since_heard = 0.0 if most > 0 else silent
        if cfg.online_learner == "prior" and not few:  # the learner is not asked where its prior does not act
            learned = None
        elif callable(learned):  # asked only here: a learner step costs more than GO's update
            learned = learned()
        raw = None if learned is None else np.asarray(learned, float)
        learned = self._learned_ok(raw, predicted, t)  # track: unchecked on a new track (_start cleared the offsets)
        prior_acts = learned is not None and cfg.sigma_learned is not None and few  # the learned prior's rows
        row = self.rows
        self.rows += 1
        graph, values = self._pending if self._pending is not None else (gtsam.NonlinearFactorGraph(), gtsam.Values())
        self._pending = None
        first = not self._track
        if first and self._resume is not None:  # a track the online map start moved: on from its solution
            (t0, p0), (t1, p1) = self._resume
            init = p1 + (p1 - p0) * min((t - t1) / max(t1 - t0, 1e-3), 5.0)
            self._resume = None
        elif first or predicted is None:  # a new track: where this row puts it, else where the last one ended
            init = self._start_point(ranges, learned, self._history[-1][2] if self._history else None)
        else:
            init = predicted
        init = apart(init, cfg.lever)
        keys = [key(row * n + k) for k in range(n)]
        for k in range(n):
            values.insert(keys[k], np.asarray(init[k], float))
        # the ranges, gated against the prediction once the geometry holds the track
        gate = cfg.outlier_gate is not None and self._held >= 20 and predicted is not None
        reference, threshold = predicted, cfg.outlier_gate
        if not gate and cfg.outlier_gate is not None and cfg.online_gate_growth is not None and self._held_t is not None:
            # the track not held: a looser gate, grown by online_gate_growth m/s since it last was, against
            # the prediction or the last estimate (a new track's first row has no prediction; a track
            # once held has left an estimate)
            reference = predicted if predicted is not None else self._history[-1][2]
            threshold = cfg.outlier_gate + cfg.online_gate_growth * (t - self._held_t)
            gate = True
        if gate:
            resid = range_residuals(reference[None], ranges[None], self.anchors, self.scale, self.offset, 1.0)
            keep = np.abs(resid) <= threshold
        else:
            keep = np.ones(int(heard.sum()), bool)
        rel = np.ones_like(ranges) if rel_sigma is None else np.asarray(rel_sigma, float)
        if self.place is not None:
            self.place_total += int(heard.sum())
            if predicted is not None:  # causal: the place this row is predicted at, before its update
                at = self.place.row_sigma(predicted, ranges)
                got = np.isfinite(at)
                rel = np.where(got, at, rel)
                self.place_found += int(got.sum())
        sigma = cfg.sigma_range * rel
        fixed = cfg.gtsam_ranges == "fixed"
        biased = cfg.online_anchor_bias is not None  # a range's clock key is then its anchor's bias
        # the tags whose ranges teach the biases; the others' ranges enter less the current estimates
        teach = heard.sum(axis=-1) >= cfg.online_anchor_bias_from if biased else np.zeros(n, bool)
        if fixed and not teach.all():  # the row's clock key, pinned: the pseudorange is then the range
            clock = clock_key(row)
            values.insert(clock, 0.0)
            graph.add(gtsam.PriorFactorDouble(clock, 0.0, CLOCK_PIN))
        for j, (k, a) in enumerate(np.argwhere(heard)):
            if not keep[j]:
                continue
            noise = robust(gtsam.noiseModel.Isotropic.Sigma(1, float(sigma[k, a] / self.scale[a])), cfg.loss,
                           cfg.f_scale)
            measured = float((ranges[k, a] - self.offset[a]) / self.scale[a])
            if fixed and teach[k]:
                graph.add(gtsam.PseudorangeFactor(keys[k], bias_key(int(a)), measured, self.anchors[a], 0.0, noise))
            elif fixed:
                measured -= float(self._bias_now[a]) if biased else 0.0
                graph.add(gtsam.PseudorangeFactor(keys[k], clock, measured, self.anchors[a], 0.0, noise))
            else:
                graph.add(gtsam.RangeFactor3(keys[k], anchor_key(int(a)), measured, noise))
        if n == 2 and cfg.lever is not None:
            graph.add(gtsam.RangeFactor3(keys[0], keys[1], cfg.lever, gtsam.noiseModel.Isotropic.Sigma(1, cfg.sigma_lever)))
        prev = self._track[-2:]
        times = [h[1] for h in list(self._history)[-2:]] if prev else []
        if prev:
            dt = max(t - times[-1], 1e-3)
            w = np.sqrt(dt / self.dt_typical) if cfg.motion_dt == "time" else 1.0
            learner_holds = cfg.online_speed_prior == "unlearned" and prior_acts and np.isfinite(learned).all()
            if cfg.sigma_speed is not None and most < 3 and not learner_holds:  # (see the module doc)
                noise = gtsam.noiseModel.Isotropic.Sigma(3, cfg.sigma_speed * dt / w)
                for k in range(n):
                    graph.add(gtsam.BetweenFactorPoint3(key(prev[-1] * n + k), keys[k], np.zeros(3), noise))
        if len(prev) == 2:
            dt0, dt1 = max(times[1] - times[0], 1e-3), max(t - times[1], 1e-3)
            w = np.sqrt(0.5 * (dt0 + dt1) / self.dt_typical) if cfg.motion_dt == "time" else 1.0
            for k in range(n):
                ks = (key(prev[0] * n + k), key(prev[1] * n + k), keys[k])
                graph.add(constant_velocity(ks, dt0, dt1, w, cfg.sigma_acc, _zeros(ks)))
        if cfg.sigma_height is not None and self.ground is not None:
            z = self.ground(np.asarray(init, float)[:, :2])
            for k in np.flatnonzero(np.isfinite(z)):
                graph.add(height(keys[k], z[k], cfg.sigma_height, _zeros([keys[k]])))
        if cfg.sigma_road is not None and self.ground is not None and (
                cfg.road_max_anchors is None or most <= cfg.road_max_anchors):  # across the map's path there
            q, normal = self.ground.road(np.asarray(init, float)[:, :2], cfg.road_near)
            for k in np.flatnonzero(np.isfinite(normal).all(axis=-1)):
                graph.add(road(keys[k], q[k], normal[k], cfg.sigma_road, _zeros([keys[k]])))
        if prior_acts:
            huber = gtsam.noiseModel.mEstimator.Huber.Create(cfg.learned_f_scale)
            noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(3, cfg.sigma_learned))
            for k in range(n):
                if np.isfinite(learned[k]).all():
                    graph.add(gtsam.PriorFactorPoint3(keys[k], learned[k], noise))
        if first:  # a weak prior holds a new track's first row where its factors leave it free
            noise = gtsam.noiseModel.Isotropic.Sigma(3, 10.0)
            for k in range(n):
                graph.add(gtsam.PriorFactorPoint3(keys[k], np.asarray(init[k], float), noise))
        stamps = {kk: float(t) for kk in keys}
        if fixed and not teach.all():
            stamps[clock] = float(t)
        if biased or not fixed:  # the anchors' bias keys, or the anchor keys: never marginalized
            stamps.update({(bias_key(a) if biased else anchor_key(a)): float(t) for a in range(len(self.anchors))})
        try:
            self.smoother.update(graph, values, stamps)
            est = np.stack([self.smoother.calculateEstimatePoint3(kk) for kk in keys])
        except RuntimeError as exc:  # a marginalization failure: start again from this row
            log.warning("online GO: smoother update failed at t=%.2f (%s); restarting", t,
                        " ".join(str(exc).split())[:160])
            self.restarts += 1
            self._start()
            self._track = []
            est = np.asarray(init, float)
            self._history.append((row, t, est))
            return est
        if not np.isfinite(est).all():
            self.restarts += 1
            self._start()
            est = np.asarray(init, float)
        else:
            self._track.append(row)
            if biased and teach.any():  # the estimates the next rows' other ranges are corrected by
                self._bias_now = self.anchor_bias()
        self._held = self._held + 1 if most >= 3 else 0
        if self._held >= 20:
            self._held_t = float(t)  # the last row at which the geometry held the track
        if cfg.online_map_start is not None and (self._track_t0 is None or t - self._track_t0 <= cfg.online_map_start):
            self._rows.append((t, ranges.copy(), np.array(rel, float), learned if prior_acts else np.full((n, 3), np.nan)))
            est = self._map_start(t, est)
        self._history.append((row, t, est))
        self.monitor.update(t, observed, est)
        if raw is not None:  # the learner's offset from the track and its own rows, for the jump check
            self._offsets[self._n_offsets % len(self._offsets)] = raw - est
            self._n_offsets += 1
            i = self._n_own % len(self._own)
            self._own[i], self._own_t[i] = raw, t
            self._n_own += 1
        return est

    def _map_start(self, t: float, est: np.ndarray) -> np.ndarray:
        """The online map start (``go.online_map_start``): over the track's first seconds, once a
        second, a track farther than ``go.map_start`` m from every training position has its last
        rows solved again as a batch window from where the track put them and from
        multilateration without each anchor (the batch map start, :func:`uloc.baselines.go.map_start_solution`);
        where an on-map solution explains them at least as well, the row's estimate is that
        solution's, and a new track starts from it at the next row. Causal: these rows only."""
        cfg = self.cfg
        if self._track_t0 is None:
            self._track_t0 = t
        if (t - self._track_t0 > cfg.online_map_start or t - self._map_checked < 1.0
                or len(self._rows) < 3 or len(self._track) < len(self._rows)):
            return est
        self._map_checked = t
        if float(np.median(self.ground.distance(est[:, :2]))) <= cfg.map_start:
            return est
        ts, rs, rel, learned = (np.stack(a) for a in zip(*self._rows, strict=True))
        if np.median((rs > 0).sum(axis=-1).max(axis=-1)) < 3:  # fewer anchors leave the position free:
            return est                                          # any place explains their ranges
        has_learned = np.isfinite(learned).all(axis=-1).any()
        problem = GOProblem(ts, rs, self.anchors, self.scale, self.offset, rel,
                            learned if has_learned else None, None, self.ground)
        batch = dataclasses.replace(cfg, mode="batch")
        window = problem.window(0, len(ts), batch, self.dt_typical)
        track = np.stack([h[2] for h in list(self._history)[-(len(ts) - 1):]] + [est])
        starts = Starts(problem, batch)  # the batch map start's: multilateration, and without each anchor
        alternatives = [track, starts.first]  # and the track, re-solved as a batch window
        for alt in starts.alternatives(0, len(ts)):
            if not any(np.array_equal(alt, b) for b in alternatives[1:]):  # (an anchor whose ranges change no fix)
                alternatives.append(alt)
        Y = map_start_solution(track, window, None, alternatives, batch, ())
        if Y is track:
            return est
        self.map_starts += 1
        self.restarts += 1
        self._start()
        self._track_t0 = ts[0]  # the same track's start, so that the check does not begin again
        self._resume = [(float(ts[-2]), Y[-2]), (float(ts[-1]), Y[-1])]
        return Y[-1]

    def anchor_bias(self) -> np.ndarray:
        """(A,) the smoother's range bias per anchor (m; zeros with ``go.online_anchor_bias`` off)."""
        if self.cfg.online_anchor_bias is None:
            return np.zeros(len(self.anchors))
        try:
            return np.array([self.smoother.calculateEstimateDouble(bias_key(a)) * SPEED_OF_LIGHT
                             for a in range(len(self.anchors))])
        except RuntimeError:  # no update yet: the values it started from
            return self._bias.copy()

    def smoothed(self, lag: int) -> np.ndarray | None:
        """The current estimate of the row ``lag`` rows back (None if it left the smoother, older
        than ``go.online_lag`` s, or belongs to an earlier track)."""
        if lag >= len(self._history) or not self._track:
            return None
        row = self._history[-1 - lag][0]
        if row < self._track[0]:  # before the current track (its rows ascend; a restart clears them)
            return None
        try:
            return np.stack([self.smoother.calculateEstimatePoint3(key(row * self.n + k)) for k in range(self.n)])
        except (RuntimeError, IndexError):  # (GTSAM: a key marginalized out is not in the estimate)
            return None


class FixedLag:
    """Each row's estimate ``lag`` rows later (``go.online_smooth_lag``): after row i's update,
    :meth:`after` takes row i - lag's estimate from the smoother (:meth:`OnlineGO.smoothed`);
    :meth:`finish` takes the last rows' from the final smoother and returns them all, NaN at the
    rows without one (they had left the smoother, or their track was restarted): those keep their
    causal estimate."""

    def __init__(self, rows: int, n_tags: int, lag: int):
        self.lag = int(lag)
        self.out = np.full((rows, n_tags, 3), np.nan)

    def after(self, i: int, online: OnlineGO) -> None:
        if i >= self.lag:
            late = online.smoothed(self.lag)
            if late is not None:
                self.out[i - self.lag] = late

    def finish(self, online: OnlineGO) -> np.ndarray:
        T = len(self.out)
        for k in range(min(self.lag, T)):  # the last rows: as late as they come
            late = online.smoothed(k)
            if late is not None:
                self.out[T - 1 - k] = late
        missing = int((~np.isfinite(self.out).all(axis=(1, 2))).sum())
        if missing:
            log.info("online GO: %d of %d rows keep their causal estimate (no smoothed one %d rows later: "
                     "older than go.online_lag, or a restart between)", missing, T, self.lag)
        return self.out.copy()


def fill(late: np.ndarray, causal: np.ndarray) -> np.ndarray:
    """``late`` (FixedLag's rows) where it has a row, else ``causal``."""
    return np.where(np.isfinite(late).all(axis=(-2, -1), keepdims=True), late, causal)


def solve_online(problem, cfg, progress=None, place=None) -> tuple[np.ndarray, tuple[int, int]]:
    """A whole sequence row by row through :class:`OnlineGO` (T, tags, 3): each row's causal
    estimate, as a deployed localizer would have given it (with ``go.online_smooth_lag``, each
    row's estimate that many rows later: :class:`FixedLag`); with a place model, also (heard
    ranges given a place sigma, heard ranges)."""
    T, n = problem.ranges.shape[:2]
    dt = np.diff(problem.t)
    online = OnlineGO(problem.anchors, cfg, n, problem.scale, problem.offset, problem.ground,
                      float(np.median(dt)) if len(dt) else 0.05, place)
    out = np.empty((T, n, 3))
    late = FixedLag(T, n, cfg.online_smooth_lag) if cfg.online_smooth_lag else None
    every = max(T // 100, 1)
    for i in range(T):
        learned = None if problem.learned is None else problem.learned[i]
        rel = None if problem.rel_sigma is None else problem.rel_sigma[i]
        out[i] = online.update(float(problem.t[i]), problem.ranges[i], learned, rel)
        if late is not None:
            late.after(i, online)
        if progress is not None and (i + 1) % every == 0:
            progress((i + 1) // every, (T + every - 1) // every)
    if late is not None:
        out = fill(late.finish(online), out)
    if online.restarts:
        log.info("online GO: %d restart(s) over %d rows%s", online.restarts, T,
                 f", {online.map_starts} of them by the online map start" if online.map_starts else "")
    flags = online.monitor.flags()
    if flags:
        log.info("online GO: anchors flagged at the end: %s", online.monitor.describe(flags))
    return out, (online.place_found, online.place_total)
