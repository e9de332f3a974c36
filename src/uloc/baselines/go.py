"""Range-only graph optimization (Wang et al. 2017 style) with known anchors.

Unknowns: both tags' positions at every 50 ms step. Factors (one unit each,
:mod:`uloc.baselines.factors`): range residuals to the anchors (robust: Huber or Cauchy weights by
iteratively reweighted least squares, applied to the range factors only, so NLOS outliers lose
weight while the motion prior and the lever stay quadratic), the fixed lever between the tags, a
constant-velocity motion prior (second differences scaled by the step times; weighted per step or
per second, ``GOConfig.motion_dt``), and the optional priors for few anchors. A sequence is one
:class:`GOProblem`; it is solved over sliding windows (:class:`GOWindow`) of ``window`` steps
overlapping by ``overlap``, each with ``scipy.optimize.least_squares`` (trf, sparse Jacobian,
lsmr): each window is small and well conditioned, memory and time stay linear in the sequence
length, and the motion prior's correlation length (seconds) is far shorter than a window, so
little is lost against a full-batch solve. Residuals are whitened by their sigmas, so the robust
loss's threshold ``f_scale`` is in units of sigma.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from importlib import resources

import numpy as np
import scipy.sparse as sp
import yaml
from scipy.optimize import least_squares

from uloc.baselines.factors import BUILT_IN, Factor, range_residuals, robust_weights  # noqa: F401 (re-exported)
from uloc.errors import OptionError
from uloc.utils import positive

#: GOConfig's defaults: the ``go`` node of the packaged baseline config
_DEFAULTS = yaml.safe_load((resources.files("uloc") / "configs" / "baseline.yaml").read_text())["go"]
LOSSES = ("huber", "cauchy", "linear")
BACKENDS = ("scipy", "gtsam")


@dataclass
class GOConfig:
    """GO's options. Their defaults are the packaged config's (``configs/baseline.yaml``, node
    ``go``: one source, read here), so ``GOConfig()`` is what ``python -m uloc baseline
    method=go`` runs; :meth:`plain` is range-only GO with every optional prior off. All option
    checks are in :meth:`check`."""

    # the solver of each window: "scipy" (least_squares with a sparse Jacobian, the factor units'
    # own residuals) or "gtsam" (GTSAM's Levenberg-Marquardt on the same graph of GTSAM's own
    # factors: uloc.baselines.gtsam_backend)
    backend: str = _DEFAULTS["backend"]
    # "batch": sliding windows over the whole recording; "online": one row at a time, each row's
    # estimate as it arrives (uloc.baselines.online, on GTSAM), with a smoother over online_lag s
    # that starts a new track after online_reset s without any anchor
    mode: str = _DEFAULTS["mode"]
    online_lag: float = _DEFAULTS["online_lag"]
    online_reset: float = _DEFAULTS["online_reset"]
    # online: a new track also where the ranges of two anchors are shorter than the distances
    # from the track's last position by more than this (m; None: off): the track is lost
    online_lost: float | None = _DEFAULTS["online_lost"]
    # online: the zero-velocity prior at the rows where no tag hears three anchors ("few"), or at
    # those less the rows where the learned prior acts ("unlearned": the learner carries the
    # motion there, where a moving vehicle's track would otherwise be held back)
    online_speed_prior: str = _DEFAULTS["online_speed_prior"]
    online_keep: int = _DEFAULTS["online_keep"]
    # online: the output is each row's estimate online_smooth_lag rows later (the fixed-lag smoother's
    # refined estimate, that many rows of latency; None: each row's own, causal). A row that has left
    # the smoother by then (older than online_lag s) or whose track was restarted keeps its own
    online_smooth_lag: int | None = _DEFAULTS["online_smooth_lag"]
    # online: the jump check's reference, the track's prediction plus the learner's running offset
    # from it ("track"), or the median of the learner's own last online_jump_rows rows, whose
    # tolerance grows by online_jump_speed m/s with the time since their median row ("learner")
    online_jump: str = _DEFAULTS["online_jump"]
    # online: where the geometry does not hold the track, ranges are still gated, against the
    # prediction (or the last estimate), at outlier_gate plus this many m/s times the time since it
    # last held (None: no gate there)
    online_gate_growth: float | None = _DEFAULTS["online_gate_growth"]
    online_jump_rows: int = _DEFAULTS["online_jump_rows"]
    online_jump_speed: float = _DEFAULTS["online_jump_speed"]
    # online: over a track's first online_map_start s (None: off), once a second, a track that
    # lies more than map_start m from every training position, with >= 3 anchors heard, has its
    # last online_map_start_rows rows solved again as a batch window from the track, from
    # multilateration and from multilateration without each anchor (the batch map start's
    # alternatives); an on-map solution that explains them at least as well starts a new track
    online_map_start: float | None = _DEFAULTS["online_map_start"]
    online_map_start_rows: int = _DEFAULTS["online_map_start_rows"]
    # online: the learner's estimate at every row, or only at the rows where its prior acts
    online_learner: str = _DEFAULTS["online_learner"]
    # online: the ranges of an anchor that the anchor monitor (uloc.baselines.health) flags as
    # biased are corrected by its bias estimate before they enter the graph
    online_bias_correction: bool = _DEFAULTS["online_bias_correction"]
    # batch (None: off): after the first pass, each anchor's median leave-one-out range residual
    # over the whole drive (uloc.baselines.health.drive_biases); an anchor whose median exceeds
    # this many metres reads long or short by a constant, and the second pass takes its ranges
    # less that median (in no recipe: on real drives GO's height error shows as a healthy
    # anchor's bias there; docs/experiments.md, 2026-12-25, evening)
    bias_check: float | None = _DEFAULTS["bias_check"]
    # online, go.gtsam_ranges=fixed: a range bias per anchor estimated by the smoother (m: the
    # zero-mean prior's sigma; None: off): each range of anchor a reads its distance plus b_a
    online_anchor_bias: float | None = _DEFAULTS["online_anchor_bias"]
    # ... learned from the ranges of a tag that hears at least this many anchors at the row; its
    # other ranges enter less the current estimate
    online_anchor_bias_from: int = _DEFAULTS["online_anchor_bias_from"]
    # GTSAM (batch and online): a range as "anchor_keys" (RangeFactor3 to the anchor's key, held
    # fixed) or "fixed" (PseudorangeFactor to the anchor's known position with a per-step clock
    # key pinned at 0: no key shared by every step, so the online smoother's tree stays a chain)
    gtsam_ranges: str = _DEFAULTS["gtsam_ranges"]
    # online: iSAM2 checks for relinearization every this many updates
    online_relinearize_skip: int = _DEFAULTS["online_relinearize_skip"]
    # GTSAM's stopping rule per round: the relative cost decrease below which it stops
    gtsam_tol: float = _DEFAULTS["gtsam_tol"]
    gtsam_damping: str = _DEFAULTS["gtsam_damping"]  # gtsam | ceres: the batch solver's damping
    sigma_range: float = _DEFAULTS["sigma_range"]  # m
    sigma_acc: float = _DEFAULTS["sigma_acc"]  # m/s^2, constant-velocity prior
    lever: float | None = _DEFAULTS["lever"]  # m between the tags; None: no lever factor
    sigma_lever: float = _DEFAULTS["sigma_lever"]  # m
    loss: str = _DEFAULTS["loss"]  # huber | cauchy (on the range factors) | linear (plain least squares)
    f_scale: float = _DEFAULTS["f_scale"]  # robust threshold, in sigmas of the range noise
    irls_iters: int = _DEFAULTS["irls_iters"]  # reweighting rounds (robust losses)
    window: int = _DEFAULTS["window"]  # steps per solve
    overlap: int = _DEFAULTS["overlap"]
    max_nfev: int = _DEFAULTS["max_nfev"]
    # start of the steps multilateration could not solve (< 3 anchors): hold the last solved
    # position, or interpolate linearly in time between the solved steps around them
    init_gaps: str = _DEFAULTS["init_gaps"]
    # optional priors for stretches with fewer than 3-4 anchors heard (None: off):
    # height: each tag's z near the ground height of the prior map at its xy (the z of the nearest
    # training position), whitened by sigma_height m; with anchors at similar heights z is the
    # worst-determined coordinate, and with 2 anchors it removes the circle of solutions
    sigma_height: float | None = _DEFAULTS["sigma_height"]
    # speed: a zero-velocity prior of sigma_speed m/s on each step, so that a long outage
    # (1-2 anchors for seconds) holds the position instead of extrapolating the velocity
    sigma_speed: float | None = _DEFAULTS["sigma_speed"]
    # outlier gate (None: off): after the robust rounds, gate_iters more rounds in which a range
    # whose residual exceeds outlier_gate m gets weight 0: a redescending loss once GO has
    # started near the answer (Huber bounds an NLOS range's pull but never removes it, and a
    # Cauchy loss from the multilateration start settles on wrong points: docs/experiments.md)
    outlier_gate: float | None = _DEFAULTS["outlier_gate"]
    gate_iters: int = _DEFAULTS["gate_iters"]
    # map start (None: off; needs outlier_gate): a window whose solution lies a median of more
    # than map_start m from every training position is solved again from each alternative start
    # (multilateration without one of the anchors: see uloc.tasks.baseline); the alternative
    # within map_near m of the map (median) with the lowest gated range cost replaces it if that
    # cost is no higher than the first solution's. A multipath range can make multilateration
    # start GO at a point off every path, where the Huber rounds settle; the gated cost then
    # prefers the start without that anchor, and the cost rule keeps a solution that is off the
    # map because the vehicle is (an uncovered drive) where it is
    map_start: float | None = _DEFAULTS["map_start"]
    map_near: float = _DEFAULTS["map_near"]
    # map start: each alternative solved with one robust and one gate round first, and only the
    # one on the map with the lowest gated cost then solved in full from there (False: every
    # alternative in full)
    map_start_screen: bool = _DEFAULTS["map_start_screen"]
    # with a place model (ranging.place_cell), where GO's second pass starts: "first", from the
    # first pass's start (multilateration), the sequence solved again as in the first pass, map
    # start included; "previous", from the first pass's solution, whose starts the map start has
    # already chosen, so the second pass runs no map start and only refines it with the place
    # sigmas (about a quarter less time on the spatial hold-out: docs/experiments.md)
    place_start: str = _DEFAULTS["place_start"]
    # ... and how its first pass solves: "full", as any GO solve; "quick", each window with one
    # robust and one gate round (quick_config), as the first pass only places the ranges in the
    # place model's cells (10 m) and, with place_start "previous", starts the second
    place_first: str = _DEFAULTS["place_first"]
    # learned prior (None: off): each tag's position tied to a learned model's estimate at that
    # step (``graph_optimize(..., learned=...)``; the CLI reads a fit run's predictions.csv),
    # whitened by sigma_learned m, with a Huber loss of threshold learned_f_scale sigmas on the
    # distance: beyond sigma_learned * learned_f_scale m its pull is constant, so where many
    # consistent ranges are heard they outweigh it (simulated: a learner 40 m off moves GO by
    # centimetres); where 1-2 anchors are heard it supplies what the ranges leave open, instead
    # of a held or drifting position
    sigma_learned: float | None = _DEFAULTS["sigma_learned"]
    learned_f_scale: float = _DEFAULTS["learned_f_scale"]
    # ... only at the steps at which no tag hears more than this many anchors (None: at every
    # step): where three or more are heard the geometry fixes the position and a learner off its
    # training map would only pull GO towards a wrong place (docs/experiments.md, Idea 4)
    learned_max_anchors: int | None = _DEFAULTS["learned_max_anchors"]
    # with it, the prior also acts at the steps at which no tag hears more than this many anchors
    # where the learner agrees with the ranges (uloc.baselines.factors.learned_steps; batch only)
    learned_check_anchors: int | None = _DEFAULTS["learned_check_anchors"]
    # ... and only where the learner agrees with the ranges heard (None: off): at a step where a tag
    # hears an anchor, the median |range residual| at the learner's estimate within this many metres
    # (uloc.baselines.factors.learned_steps; batch only)
    learned_agree: float | None = _DEFAULTS["learned_agree"]
    # ... from the learner's running median (None: its raw estimates): per tag and axis over
    # 2 * learned_smooth + 1 steps. The learner's window ends are 50 ms apart and its single-window
    # errors come and go (tens of metres from one window to the next where few anchors are heard:
    # its input is near empty); a median keeps a steady drive's positions (that of a monotone
    # stretch is its middle value) and drops the jumps
    learned_smooth: int | None = _DEFAULTS["learned_smooth"]
    # ... weakened where the learner says it is unsure (None: off): with a Gaussian head's
    # per-step sigma, a tag's prior sigma is sigma_learned * max(1, head / learned_sigma_ref) **
    # learned_sigma_power, head = the root of the sum of the three axes' variances (m; a head's
    # sigma grows less than its error does, hence the power; ``graph_optimize(...,
    # learned_sigma=...)`` takes the result per step and tag). Where one or two anchors are heard
    # the learner's input is near empty and it can be tens of metres off; a head that knows
    # this hands those steps back to the ranges and the motion priors
    learned_sigma_ref: float | None = _DEFAULTS["learned_sigma_ref"]
    learned_sigma_power: float = _DEFAULTS["learned_sigma_power"]
    # ... without the learner's jumps (None: off): a tag's learned position is dropped (no prior at
    # that step) where it lies more than learned_jump m from the learner's running median over
    # 2 * learned_jump_window + 1 steps. Where one or two anchors are heard the learner can jump by
    # tens of metres between windows 50 ms apart; a median in place of the raw estimates
    # (learned_smooth) is wrong where the learner is wrong most of the time, while dropping the
    # jumps keeps the raw estimates where they agree with their neighbours
    learned_jump: float | None = _DEFAULTS["learned_jump"]
    learned_jump_window: int = _DEFAULTS["learned_jump_window"]
    # road prior (None: off): at the steps at which no tag hears more than road_max_anchors
    # anchors (None: at every step), each tag's distance across the prior map's path, sigma_road
    # m: its xy offset from the nearest training position, within road_near m of the current
    # estimate, along that position's normal (the path's direction there: the training drive's
    # own at that step), both held fixed within a reweighting round like the ground height. Only
    # across the path: a tie to the nearest point itself would hold the vehicle where it was at
    # the round's start. With one or two anchors heard on a mapped road the ranges leave a circle
    # or two points; the road is what a driver knows there. Off the map (farther than road_near)
    # and where the training drive stood still (no direction) it says nothing
    sigma_road: float | None = _DEFAULTS["sigma_road"]
    road_near: float = _DEFAULTS["road_near"]
    road_max_anchors: int | None = _DEFAULTS["road_max_anchors"]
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
    motion_dt: str = _DEFAULTS["motion_dt"]
    # stitch prior (None: off): each window after the first starts where the previous one's
    # solution is: its first two steps (a position and a velocity) tied to that solution, sigma_stitch
    # m. Without it each window re-solves its overlap freely, and where few anchors are heard two
    # windows can settle on different solutions, which the stitch turns into a jump of metres (on
    # MCD nearly every jump of GO's track of more than 15 m/s above the vehicle's was at a window's
    # first step)
    sigma_stitch: float | None = _DEFAULTS["sigma_stitch"]
    # further priors, each one factor unit (uloc.baselines.factors): {name: {_target_:
    # <module.Class>, <option>: <value>, ...}}, stacked after the built-in factors
    priors: dict = field(default_factory=lambda: dict(_DEFAULTS["priors"]))

    @classmethod
    def plain(cls, **options) -> GOConfig:
        """Range-only GO: ranges, the lever and the constant-velocity prior, every optional prior
        off (:data:`PLAIN`), the learned prior (given ``sigma_learned``) at every step and with
        the learner's raw estimates; ``options`` on top."""
        return cls(**{**PLAIN, **options})

    def check(self) -> GOConfig:
        """Every option's value, with a one-line ``go.<option>=<value>: ...`` error (also a
        ValueError) for the first that is out of range; returns self."""
        def bad(name, what):
            raise OptionError(f"go.{name}={getattr(self, name)}: {what}")

        def real(name, optional=False, what="a number > 0"):
            positive(getattr(self, name), f"go.{name}", what + (", or null" if optional else ""), optional,
                     error=OptionError)

        def count(name, least, what, optional=False):
            value = getattr(self, name)
            if value is None and optional:
                return
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                bad(name, what + (", or null" if optional else ""))

        for name in ("sigma_range", "sigma_acc", "sigma_lever", "f_scale", "map_near"):
            real(name)
        real("lever", optional=True, what="a distance in metres > 0")
        if self.backend not in BACKENDS:
            bad("backend", f"choose {' or '.join(BACKENDS)}")
        if self.mode not in ("batch", "online"):
            bad("mode", "choose batch or online")
        real("online_lag", what="a time in seconds > 0")
        real("online_reset", what="a time in seconds > 0")
        real("online_lost", optional=True, what="a distance in metres > 0")
        count("online_keep", 3, "a number of rows >= 3")
        count("online_smooth_lag", 1, "a number of rows >= 1", optional=True)
        if self.online_smooth_lag is not None and self.online_smooth_lag >= self.online_keep:
            bad("online_smooth_lag", f"fewer rows than go.online_keep ({self.online_keep}), the estimates kept")
        real("online_map_start", optional=True, what="a time in seconds > 0")
        count("online_map_start_rows", 3, "a number of rows >= 3")
        if self.online_map_start is not None and self.map_start is None:
            bad("online_map_start", "needs go.map_start (its off-map distance)")
        if self.online_map_start is not None and self.outlier_gate is None:
            bad("online_map_start", "needs go.outlier_gate (the gated cost that compares the solutions)")
        if self.online_learner not in ("every", "prior"):
            bad("online_learner", "choose every or prior")
        if self.online_speed_prior not in ("few", "unlearned"):
            bad("online_speed_prior", "choose few or unlearned")
        if self.online_jump not in ("track", "learner"):
            bad("online_jump", "choose track or learner")
        if not isinstance(self.online_bias_correction, bool):
            bad("online_bias_correction", "true or false")
        real("bias_check", optional=True, what="a bias in metres > 0")
        if self.bias_check is not None and self.mode != "batch":
            bad("bias_check", "batch GO only (go.mode=batch; online the anchor monitor flags a bias)")
        real("online_anchor_bias", optional=True, what="a bias sigma in metres > 0")
        count("online_anchor_bias_from", 1, "a number of anchors >= 1")
        if self.online_anchor_bias is not None and self.gtsam_ranges != "fixed":
            bad("online_anchor_bias", "needs go.gtsam_ranges=fixed (the bias is the anchor's clock key)")
        if self.gtsam_ranges not in ("anchor_keys", "fixed"):
            bad("gtsam_ranges", "choose anchor_keys or fixed")
        count("online_relinearize_skip", 1, "a number of updates >= 1")
        real("gtsam_tol", what="a fraction > 0")
        if self.gtsam_damping not in ("gtsam", "ceres"):
            bad("gtsam_damping", "choose gtsam or ceres")
        if self.loss not in LOSSES:
            bad("loss", f"choose {', '.join(LOSSES)}")
        count("irls_iters", 1, "a number of rounds >= 1")
        count("gate_iters", 0, "a number of rounds >= 0")
        count("window", 3, "a number of steps >= 3")
        count("max_nfev", 1, "a number of evaluations >= 1")
        if isinstance(self.overlap, bool) or not isinstance(self.overlap, int) or not 0 <= self.overlap < self.window:
            bad("overlap", f"a number of steps in 0..{self.window - 1} (less than go.window)")
        if self.init_gaps not in ("hold", "interpolate"):
            bad("init_gaps", "choose hold or interpolate")
        if self.motion_dt not in ("step", "time"):
            bad("motion_dt", "choose step or time")
        for name in ("sigma_height", "sigma_speed", "outlier_gate", "sigma_learned", "sigma_stitch"):
            real(name, optional=True, what="a distance in metres > 0" if name != "sigma_speed" else "a speed in m/s > 0")
        real("map_start", optional=True, what="a distance in metres > 0")
        if not isinstance(self.map_start_screen, bool):
            bad("map_start_screen", "true or false")
        if self.place_start not in ("first", "previous"):
            bad("place_start", "choose first or previous")
        if self.place_first not in ("full", "quick"):
            bad("place_first", "choose full or quick")
        if self.map_start is not None and self.outlier_gate is None:
            raise OptionError("go.map_start needs go.outlier_gate (its gated cost compares the starts): set a gate "
                              "or go.map_start=null")
        real("learned_f_scale", what="a Huber threshold in sigmas > 0")
        count("learned_smooth", 0, "a number of steps >= 0", optional=True)
        real("learned_sigma_ref", optional=True, what="a head sigma in metres > 0")
        real("learned_sigma_power", what="a number > 0")
        real("learned_jump", optional=True, what="a distance in metres > 0")
        count("learned_jump_window", 1, "a number of steps >= 1")
        count("online_jump_rows", 1, "a number of rows >= 1")
        real("online_gate_growth", optional=True, what="a speed in m/s > 0")
        real("online_jump_speed", what="a speed in m/s > 0")
        real("sigma_road", optional=True, what="a distance in metres > 0")
        real("road_near", what="a distance in metres > 0")
        for name in ("learned_max_anchors", "road_max_anchors"):
            count(name, 0, "a number of anchors >= 0", optional=True)
        real("learned_agree", optional=True, what="a distance in metres > 0")
        if self.learned_agree is not None and self.mode == "online":
            bad("learned_agree", "batch GO only (go.mode=batch)")
        if self.learned_check_anchors is not None:
            most = self.learned_max_anchors
            count("learned_check_anchors", 0 if most is None else most + 1,
                  f"a number of anchors > go.learned_max_anchors ({most})", optional=True)
            if most is None:
                bad("learned_check_anchors", "needs go.learned_max_anchors (the prior acts at every step without it)")
            if self.outlier_gate is None:
                bad("learned_check_anchors", "needs go.outlier_gate (the residual within which the learner agrees)")
            if self.mode == "online":
                bad("learned_check_anchors", "batch GO only (go.mode=batch)")
        if not isinstance(self.priors, dict) or not all(isinstance(v, dict) and v.get("_target_")
                                                        for v in self.priors.values()):
            raise OptionError(f"go.priors={self.priors}: expected {{<name>: {{_target_: <module.Class>, ...}}}}")
        return self

    def extra_priors(self) -> list[tuple[type, dict]]:
        """``priors`` as (factor class, its options), in the order given."""
        if not self.priors:
            return []
        import hydra  # only to resolve a named class: GO's workers otherwise never import it

        out = []
        for name, spec in self.priors.items():
            options = {k: v for k, v in spec.items() if k != "_target_"}
            try:
                cls = hydra.utils.get_class(str(spec["_target_"]))
            except Exception as exc:
                raise OptionError(f"go.priors.{name}._target_={spec['_target_']}: cannot be imported ({exc})") from None
            if not (isinstance(cls, type) and issubclass(cls, Factor)):
                raise OptionError(f"go.priors.{name}._target_={spec['_target_']}: not a uloc.baselines.factors.Factor")
            out.append((cls, options))
        return out



#: :meth:`GOConfig.plain`: the optional priors off, the learned prior at every step and raw
PLAIN = {"sigma_height": None, "sigma_speed": None, "outlier_gate": None, "map_start": None, "sigma_learned": None,
         "learned_max_anchors": None, "learned_check_anchors": None, "learned_jump": None, "sigma_road": None,
         "sigma_stitch": None, "learned_smooth": None, "learned_sigma_ref": None, "online_lost": None,
         "online_map_start": None, "priors": {}}


def gate_learned(learned: np.ndarray, cfg: GOConfig) -> np.ndarray:
    """The learned positions (T, tags, 3) with NaN at the steps and tags that ``cfg.learned_jump``
    drops (a jump away from the learner's running median); unchanged where it is off."""
    out = learned.astype(float).copy()
    if cfg.learned_jump is None:
        return out
    cfg.check()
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


def motion_weights(t, cfg: GOConfig, dt_typical=None):
    """The motion priors' factors' weights (``GOConfig.motion_dt``): per step pair (T - 1,) for the
    zero-velocity prior and per step triple (T - 2,) for the constant-velocity prior; 1 with
    "step", sqrt(duration / dt_typical) with "time" (dt_typical None: this window's median step)."""
    dt = np.diff(t)
    if cfg.motion_dt == "step" or len(dt) == 0:
        return np.ones(len(dt)), np.ones(max(len(dt) - 1, 0))
    ref = float(np.median(dt)) if dt_typical is None else float(dt_typical)
    return np.sqrt(dt / ref), np.sqrt(0.5 * (dt[:-1] + dt[1:]) / ref)


@dataclass(frozen=True)
class GOProblem:
    """One sequence's GO problem: times (T,), ranges (T, tags, A), the anchors (A, 3) with each
    one's range scale and offset (A,), and what the priors need: each range's sigma relative to
    ``sigma_range`` (T, tags, A; e.g. from a range model), the learner's tag positions (T, tags,
    3; NaN where it has none) and its per-step sigma (T, tags), the prior map
    (:class:`GroundMap`). Positions are in the anchors' frame."""

    t: np.ndarray
    ranges: np.ndarray
    anchors: np.ndarray
    scale: np.ndarray | None = None
    offset: np.ndarray | None = None
    rel_sigma: np.ndarray | None = None
    learned: np.ndarray | None = None
    learned_sigma: np.ndarray | None = None
    ground: GroundMap | None = None

    def __post_init__(self):
        A = self.anchors.shape[0]
        object.__setattr__(self, "scale", np.ones(A) if self.scale is None else np.asarray(self.scale, float))
        object.__setattr__(self, "offset", np.zeros(A) if self.offset is None else np.asarray(self.offset, float))
        shape = self.ranges.shape
        rel = self.rel_sigma
        if rel is not None and (rel.shape != shape or not (rel[self.ranges > 0] > 0).all()):
            raise ValueError(f"rel_sigma must be positive where a range is heard, shape {shape}, got {rel.shape}")
        if self.learned is not None and self.learned.shape != (*shape[:2], 3):
            raise ValueError(f"learned positions {self.learned.shape} do not match the steps and tags "
                             f"{(*shape[:2], 3)}")
        sig = self.learned_sigma
        if sig is not None and (self.learned is None or sig.shape != shape[:2] or not (sig > 0).all()):
            raise ValueError(f"learned_sigma must be positive, one per step and tag {shape[:2]}, with the "
                             f"learned positions; got {getattr(sig, 'shape', None)}")

    def __len__(self) -> int:
        return len(self.t)

    def window(self, s: int, e: int, cfg: GOConfig, dt_typical: float | None, stitch=None) -> GOWindow:
        return GOWindow(self, s, e, cfg, dt_typical, stitch)


class GOWindow:
    """Steps ``s:e`` of a :class:`GOProblem`, with what its factors share: the steps' durations,
    the motion priors' weights, each heard range's sigma; ``stitch``: the previous window's
    solution at this one's first steps (k, tags, 3), for ``sigma_stitch``."""

    def __init__(self, problem: GOProblem, s: int, e: int, cfg: GOConfig, dt_typical: float | None, stitch=None):
        def part(a):
            return None if a is None else a[s:e]

        self.t, self.ranges = problem.t[s:e], problem.ranges[s:e]
        self.anchors, self.scale, self.offset = problem.anchors, problem.scale, problem.offset
        self.learned, self.learned_sigma, self.ground = part(problem.learned), part(problem.learned_sigma), problem.ground
        self.rel_sigma = part(problem.rel_sigma)
        self.T, self.n_tags = self.ranges.shape[:2]
        self.dt = np.diff(self.t)
        self.w_speed, self.w_acc = motion_weights(self.t, cfg, dt_typical)
        # each heard range's sigma (m), in the order of the range residuals: fixed per window
        self.sigma = cfg.sigma_range if self.rel_sigma is None else cfg.sigma_range * self.rel_sigma[self.ranges > 0]
        if stitch is not None and cfg.sigma_stitch is None:
            raise ValueError("the stitch positions need go.sigma_stitch (their sigma)")
        self.stitch = stitch


def _factors(cfg: GOConfig, window: GOWindow, priors) -> list[Factor]:
    """The window's factors: the built-in ones that act there, then the further priors."""
    out = [cls(cfg, window) for cls in BUILT_IN if cls.active(cfg, window)]
    return out + [cls(cfg, window, **options) for cls, options in priors if cls.active(cfg, window)]


def _sparsity(factors: list[Factor], n_unknowns: int) -> sp.csr_matrix:
    rows, cols, offset = [], [], 0
    for f in factors:
        r, c = f.sparsity()
        rows.append(np.asarray(r) + offset)
        cols.append(np.asarray(c))
        offset += int(r.max()) + 1 if len(r) else 0
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    return sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(offset, n_unknowns))


def _residuals(x, factors: list[Factor], shape):
    P = x.reshape(shape)
    return np.concatenate([f.residuals(P) for f in factors])


def solve_window(window: GOWindow, x0: np.ndarray, cfg: GOConfig, priors=()) -> np.ndarray:
    """One window's tag positions (T, tags, 3) from the start ``x0`` (T, tags, 3) with
    ``cfg.backend``'s solver. scipy: rounds of reweighting (each factor refreshes what it holds
    fixed), each a ``least_squares`` solve; then the outlier gate's rounds. ``priors``: further
    factors, (class, options) pairs."""
    if cfg.backend == "gtsam":
        from uloc.baselines import gtsam_backend

        return gtsam_backend.solve_window(window, x0, cfg, priors)
    if (cfg.sigma_height is not None or cfg.sigma_road is not None) and window.ground is None:
        raise ValueError("go.sigma_height and go.sigma_road need the training positions (ground map)")
    factors = _factors(cfg, window, priors)
    shape = (window.T, window.n_tags, 3)
    sparsity = _sparsity(factors, int(np.prod(shape)))
    x = x0.ravel().astype(float)
    rounds = 1 if cfg.loss == "linear" and not any(f.refreshes for f in factors[1:]) else cfg.irls_iters
    gate_rounds = 0 if cfg.outlier_gate is None else cfg.gate_iters
    for i in range(rounds + gate_rounds):
        P = x.reshape(shape)
        for f in factors:
            f.reweight(P, i, rounds)
        x = least_squares(_residuals, x, args=(factors, shape), jac_sparsity=sparsity, method="trf",
                          tr_solver="lsmr", max_nfev=cfg.max_nfev, x_scale="jac").x
    return x.reshape(shape)


def _gated_cost(X, window: GOWindow, cfg: GOConfig) -> float:
    """Sum over the heard ranges of min(residual, gate)^2 in m^2: a truncated loss, so a range
    that a solution leaves out costs the same whatever its error (unweighted: every range's
    residual in metres)."""
    r = range_residuals(X, window.ranges, window.anchors, window.scale, window.offset, 1.0)
    return float(np.minimum(r**2, cfg.outlier_gate**2).sum())


def quick_config(cfg: GOConfig) -> GOConfig:
    """``cfg`` with one robust and one gate round per window: a solve that only needs to land
    near the answer (the map start's screen, a place model's first pass)."""
    return replace(cfg, irls_iters=1, gate_iters=min(cfg.gate_iters, 1))


def map_start_solution(X, window: GOWindow, init, alternatives, cfg: GOConfig, priors) -> np.ndarray:
    """X, or the on-map solution from an alternative start that explains the ranges at least as
    well when X lies off the map (see ``GOConfig.map_start``); init, alternatives: this window's
    first start and further starts, (T, tags, 3) each."""
    ground = window.ground
    off = lambda P: float(np.median(ground.distance(P[..., :2].reshape(-1, 2))))  # noqa: E731
    if off(X) <= cfg.map_start:
        return X
    starts = [start for start in alternatives  # (init None: every alternative)
              if init is None or not np.array_equal(start, init)]  # equal mostly without an anchor this window does not hear
    if cfg.map_start_screen and len(starts) > 1:  # the screen's best alone is solved in full
        quick = quick_config(cfg)
        screened = [(Y, _gated_cost(Y, window, cfg)) for Y in (solve_window(window, s, quick, priors) for s in starts)]
        screened = [(Y, c) for Y, c in screened if off(Y) <= cfg.map_near]
        starts = [min(screened, key=lambda yc: yc[1])[0]] if screened else []
    best, best_cost = X, _gated_cost(X, window, cfg)
    for start in starts:
        Y = solve_window(window, start, cfg, priors)
        if off(Y) <= cfg.map_near:
            cost = _gated_cost(Y, window, cfg)
            if cost <= best_cost:
                best, best_cost = Y, cost
    return best


def solve(problem: GOProblem, init: np.ndarray, cfg: GOConfig, progress=None, alternatives=None,
          priors=None) -> np.ndarray:
    """Tag positions (T, tags, 3) of ``problem`` from the start ``init`` (T, tags, 3), e.g. from
    multilateration. Windows are solved in order, each starting from the previous one's overlap
    (and tied to it with ``sigma_stitch``). ``alternatives``: further starts for
    ``cfg.map_start``, a list of (T, tags, 3) or a function of (s, e) giving them over steps
    ``s:e`` (called only for a window off the map); ``priors``: further factors as (class, options) pairs (default:
    ``cfg.priors``'s); ``progress(i, n)`` after each window."""
    cfg.check()
    priors = cfg.extra_priors() if priors is None else list(priors)
    T = len(problem)
    if cfg.map_start is not None and problem.ground is None:
        raise ValueError("go.map_start needs go.outlier_gate and the training positions (ground map)")
    if problem.learned is not None and cfg.sigma_learned is None:
        raise ValueError("the learned positions need go.sigma_learned (their sigma)")
    if problem.learned is not None:
        learned = problem.learned
        if cfg.learned_smooth is not None:  # over the whole sequence, once
            learned = smooth_learned(learned, cfg.learned_smooth)
        if cfg.learned_jump is not None:  # without the learner's jumps
            learned = gate_learned(learned, cfg)
        problem = replace(problem, learned=learned)
    out = init.astype(float).copy()
    dt_typical = float(np.median(np.diff(problem.t))) if T >= 2 else None  # for cfg.motion_dt "time"
    step = max(cfg.window - cfg.overlap, 1)
    starts = list(range(0, max(T - cfg.overlap, 1), step))
    for i, s in enumerate(starts):
        e = min(s + cfg.window, T)
        stitch = out[s:min(s + 2, e)].copy() if i > 0 and cfg.sigma_stitch is not None else None
        window = problem.window(s, e, cfg, dt_typical, stitch)
        X = solve_window(window, out[s:e], cfg, priors)
        if cfg.map_start is not None and alternatives:
            X = map_start_solution(X, window, init[s:e], alternatives(s, e) if callable(alternatives)
                           else [a[s:e] for a in alternatives], cfg, priors)
        out[s:e] = X
        if progress is not None:
            progress(i + 1, len(starts))
    return out


def graph_optimize(t, ranges, anchors, init, scale=None, offset=None, cfg: GOConfig | None = None,
                   progress=None, ground=None, alternatives=None, learned=None, rel_sigma=None,
                   learned_sigma=None, priors=None) -> np.ndarray:
    """:func:`solve` of the :class:`GOProblem` of these arrays (the library's one-call form;
    ``cfg`` default :meth:`GOConfig.plain`)."""
    problem = GOProblem(np.asarray(t, float), ranges, anchors, scale, offset, rel_sigma, learned, learned_sigma,
                        ground)
    return solve(problem, init, cfg or GOConfig.plain(), progress, alternatives, priors)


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
