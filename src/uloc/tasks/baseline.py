"""``baseline``: the classical baselines scored like the learned models.

    python -m uloc baseline method=go data=mcd [anchors=surveyed|calibrated]
    python -m uloc baseline method=multilateration data=mcd
    python -m uloc baseline method=go data=mcd learned=<fit run>/predictions.csv
    python -m uloc baseline method=go data=mcd ranging.model=power [learned=...]

With ``learned=``, GO is a hybrid: at the steps at which no tag hears more than
``go.learned_max_anchors`` anchors, each tag's position is also tied to the learned model's
estimate for the window ending at that step (its causal output), so that through an outage the
learner supplies what the ranges leave open; where the ranges fix the position GO stays pure
geometry (``GOConfig``). With ``ranging.model=power`` each range is corrected by, and weighted
with, a range-error model fitted on the training sequences' power readings
(``uloc.baselines.ranging``); ``ranging.place_cell=<m>`` also weighs each range by its anchor's
spread where the tag is (solving twice).
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, fields, replace

import numpy as np
from omegaconf import OmegaConf

from uloc.baselines.calibration import calibrate_anchors
from uloc.baselines.estimate import Job, estimate_all
from uloc.baselines.go import (
    GOConfig,
    GOProblem,
    GroundMap,
    learned_sigma_from_head,
    path_directions,
)
from uloc.baselines.ranging import PlaceModel, RangeModel, fit_place_model, fit_range_model
from uloc.errors import ULocError
from uloc.evaluation.estimates import Estimates
from uloc.tasks import builders, reporting, resources, tracking
from uloc.utils import positive

log = logging.getLogger("uloc")
METHODS = ("go", "multilateration")
ANCHORS = ("surveyed", "calibrated")
RANGING = (None, "power")


def _n_jobs(value) -> int:
    """The processes that solve the test sequences: ``n_jobs`` (an integer >= 1), or for null this
    job's thread budget (ULOC_NUM_THREADS, its share under the joblib launcher, SLURM's CPUs),
    else every core."""
    if value is None:
        budget, _ = resources.thread_budget()
        return budget or os.cpu_count() or 1
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ULocError(f"n_jobs={value}: the number of processes for the test sequences, an integer >= 1, "
                        "or null (one per core)")
    return value


def _power(seq, dm, path_hint: str):
    """The sequence's (T, tags, A, 2) power readings, or a one-line error naming it."""
    if seq.power is None:
        raise ULocError(f"ranging.model=power: sequence {seq.name} ({seq.path or path_hint}) has no power readings "
                        "(fps/rss columns)")
    return seq.power[:, list(dm.tag_index)]


def _training_ranges(dm, train) -> tuple[np.ndarray, np.ndarray]:
    """The training sequences' ranges (R, tags, A) and power readings (R, tags, A, 2), stacked."""
    ranges = np.concatenate([s.ranges[:, list(dm.tag_index)] for s in train])
    return ranges, np.concatenate([_power(s, dm, "training data") for s in train])


def _fit_ranging(cfg, positions, ranges, power, anchors, scale, offset) -> RangeModel:
    """The range-error model of ``ranging.model=power`` from the training sequences; positions
    (R, tags, 3) are their labels in the anchors' frame, ranges and power ``_training_ranges``'."""
    r = cfg.ranging
    try:
        model = fit_range_model(positions, ranges, power, anchors, scale, offset, fps_edges=list(r.fps_edges),
                                gap_edges=list(r.gap_edges), min_count=int(r.min_count), quantile=float(r.quantile))
    except ValueError as e:
        raise ULocError(f"ranging.model=power: {e}") from None
    print(f"[uloc] range model from {int(model.count.sum()):,} training ranges: median error "
          f"{model.global_bias:.2f} m, |deviation| q{float(r.quantile):g} {model.global_spread:.2f} m, "
          f"in the most populated bin {model.ref_spread:.2f} m (a range's sigma: ranging.sigma_typical "
          f"{float(r.sigma_typical):g} m x its bin's / that); "
          "bias/spread m (count) per bin:")
    print(model.table(), flush=True)
    return model


def _fit_place(cfg, positions, ranges, power, anchors, scale, offset, model: RangeModel) -> PlaceModel:
    """The per-place range spreads of ``ranging.place_cell`` from the training sequences."""
    r = cfg.ranging
    place = fit_place_model(positions, ranges, power, anchors, model, scale, offset, cell=float(r.place_cell),
                            min_count=int(r.place_min_count), quantile=float(r.quantile))
    print(f"[uloc] place model: {place.cells():,} (cell, anchor) pairs of {float(r.place_cell):g} m with >= "
          f"{int(r.place_min_count)} training ranges", flush=True)
    return place


def _check_place(cfg, method: str, ranging) -> None:
    """One-line errors for ``ranging.place_cell`` / ``ranging.place_min_count``."""
    r = cfg.ranging
    cell = r.get("place_cell")
    if cell is None:
        return
    least = r.place_min_count  # baseline.yaml's default, read as _fit_place reads it
    positive(cell, "ranging.place_cell", "a cell size in metres > 0, or null")
    if isinstance(least, bool) or not isinstance(least, int) or least < 1:
        raise ULocError(f"ranging.place_min_count={least}: a number of training ranges >= 1")
    if ranging != "power" or method != "go":
        raise ULocError("ranging.place_cell refines the power range model's sigmas in GO: it needs "
                        "method=go ranging.model=power")


def go_config(node) -> GOConfig:
    """``go``'s options as a checked :class:`GOConfig` (one-line errors for an unknown option or
    a value out of range)."""
    options = OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else dict(node)
    known = {f.name for f in fields(GOConfig)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ULocError(f"go.{unknown[0]}: unknown GO option (see uloc.baselines.go.GOConfig)")
    return GOConfig(**options).check()


@dataclass
class Geometry:
    """What GO needs of a site besides the test ranges: the data module (set up for ``test``), the
    site, the anchors (frame G when surveyed, the labels' when calibrated) with their range scale
    and offset, the map from the anchors' frame to the labels', the prior map (``GroundMap``), the
    power and place range models, GO's options (sigma_range set for the range model), the
    training sequences' median step (s; None without them) and the metrics gathered on the way
    (the calibration's anchor errors)."""

    dm: object
    site: object
    anchors: np.ndarray
    scale: np.ndarray | None
    offset: np.ndarray | None
    to_label: object
    ground: GroundMap | None
    model: RangeModel | None
    place: PlaceModel | None
    go_cfg: GOConfig
    label_in_l: bool
    which: str
    dt_typical: float | None
    extra: dict


def in_space(pos: np.ndarray) -> np.ndarray:
    """Positions (..., pos_dim) as GO's 3-D points: planar labels (RoNet's x, y) on the plane
    z = 0, the plane the tags move in; 3-D positions as they are."""
    pos = np.asarray(pos, float)
    return pos if pos.shape[-1] == 3 else np.concatenate([pos, np.zeros(pos.shape[:-1] + (1,))], axis=-1)


def geometry(cfg, go_cfg: GOConfig, method: str = "go") -> Geometry:
    """The site's :class:`Geometry` for ``cfg`` (a ``baseline`` config), fitted on its training
    sequences where an option needs them."""
    which, ranging, road = str(cfg.anchors), cfg.ranging.model, go_cfg.sigma_road
    dm = builders.build_datamodule(cfg.data)
    dm.set_scaler({"x_min": np.zeros(1), "x_span": np.ones(1), "y_min": np.zeros(1), "y_span": np.ones(1)})
    dm.setup("test")
    has_site = hasattr(dm, "site")  # data without a site file (RoNet): calibrated anchors only
    site = dm.site() if has_site else None
    if site is None and which == "surveyed":
        where = f"no site.yaml next to the label folders of {dm.root}" if has_site else "no site file"
        raise ULocError(f"data={dm.name}: anchors=surveyed needs the surveyed anchors ({where}); "
                        "anchors=calibrated fits them to the training labels")
    label_in_l = getattr(dm, "label_source", "gndtruth") == "slamprior"
    extra: dict[str, float] = {}
    needs_ground = method == "go" and any(v is not None for v in (go_cfg.sigma_height, go_cfg.map_start, road))
    needs_train = which == "calibrated" or needs_ground or ranging is not None
    train = dm.drop_holdout(dm.load_sequences("train")) if needs_train else []
    if needs_train and not train:
        what = ("anchors=calibrated" if which == "calibrated" else "ranging.model=power" if ranging is not None
                else "go.sigma_height / go.map_start / go.sigma_road")
        raise ULocError(f"{what} needs training sequences (data.train)")
    train_pos = np.concatenate([in_space(s.pos[:, list(dm.tag_index)]) for s in train]) if train else None
    if which == "surveyed":
        anchors, scale, offset = site.anchors, None, None  # frame G
        to_label = site.to_l if label_in_l else (lambda p: p)
    else:
        rng = np.concatenate([s.ranges[:, list(dm.tag_index)] for s in train])
        cal = calibrate_anchors(train_pos, rng, f_scale=float(cfg.calibration.f_scale),
                                fit_scale=bool(cfg.calibration.fit_scale))
        anchors, scale, offset = cal.anchors, cal.scale, cal.offset  # the labels' frame
        to_label = lambda p: p  # noqa: E731
        # the error to the survey where there is one (frame G); without a site file, NaN
        err = (np.full(len(anchors), np.nan) if site is None
               else np.linalg.norm(dm.label_to_g(site)(cal.anchors) - site.anchors, axis=1))
        print("[uloc] calibrated anchors (" + ("no survey to compare with" if site is None
              else "error to the surveyed positions, frame G") + "):")
        print(f"{'anchor':>6} {'ranges':>8} {'error m':>8} {'scale':>7} {'offset m':>9} {'rms m':>7}   position m")
        for a in range(len(err)):
            print(f"{a:>6} {cal.n_ranges[a]:>8} {err[a]:>8.2f} {cal.scale[a]:>7.3f} {cal.offset[a]:>9.2f} "
                  f"{cal.rms_residual[a]:>7.2f}   {np.array2string(cal.anchors[a], precision=2)}")
            if np.isfinite(err[a]):
                extra[f"calib/anchor_error/{a}"] = float(err[a])
        if np.isfinite(err).any():
            extra["calib/anchor_error_median"] = float(np.nanmedian(err))
        if np.isnan(anchors).any():
            bad = [str(a) for a in np.flatnonzero(np.isnan(anchors[:, 0]))]
            raise ULocError(f"anchors=calibrated: anchors {', '.join(bad)} have too few training ranges to calibrate")

    # the training positions in the anchors' frame (G for surveyed anchors)
    train_in_a = None if train_pos is None else dm.label_to_g(site)(train_pos) if which == "surveyed" else train_pos
    directions = None  # the training drives' own directions, in the anchors' frame, for go.sigma_road
    if needs_ground and road is not None:  # per sequence: a drive's direction ends where it does
        per_seq = np.split(train_in_a, np.cumsum([len(s) for s in train])[:-1])
        directions = np.concatenate([path_directions(p, s.t) for p, s in zip(per_seq, train, strict=True)])
    # the prior map's terrain (and paths)
    ground = GroundMap(train_in_a.reshape(-1, 3), directions=directions) if needs_ground else None
    model = place = None
    if ranging is not None:  # the training ranges and power, stacked once for both models
        train_ranges, train_power = _training_ranges(dm, train)
        model = _fit_ranging(cfg, train_in_a, train_ranges, train_power, anchors, scale, offset)
        if cfg.ranging.get("place_cell") is not None:
            place = _fit_place(cfg, train_in_a, train_ranges, train_power, anchors, scale, offset, model)
    if model is not None:  # the model's sigmas are relative to a typical range's: ranging.sigma_typical
        go_cfg = replace(go_cfg, sigma_range=float(cfg.ranging.sigma_typical))
    dt_typical = float(np.median(np.concatenate([np.diff(s.t) for s in train]))) if train else None
    return Geometry(dm, site, anchors, scale, offset, to_label, ground, model, place, go_cfg, label_in_l, which,
                    dt_typical, extra)


def baseline(cfg):
    resources.quiet_known_warnings()
    resources.set_threads()  # torch and BLAS outside the solves (which run BLAS on one thread: estimate_all)
    method, which = str(cfg.method), str(cfg.anchors)
    ranging = cfg.ranging.model
    if method not in METHODS:
        raise ULocError(f"method={method}: choose from {', '.join(METHODS)}")
    if which not in ANCHORS:
        raise ULocError(f"anchors={which}: choose from {', '.join(ANCHORS)}")
    if ranging not in RANGING:
        raise ULocError(f"ranging.model={ranging}: choose from null, power")
    go_cfg = go_config(cfg.go)
    _check_place(cfg, method, ranging)
    n_jobs = _n_jobs(cfg.get("n_jobs"))
    learned_path = cfg.get("learned")
    if learned_path is None:  # go.sigma_learned has a default; the prior acts only with learned=
        go_cfg = replace(go_cfg, sigma_learned=None)
    elif method == "go" and go_cfg.sigma_learned is None:
        raise ULocError("learned= needs go.sigma_learned=<m> (the learned prior's sigma), not null")
    if method != "go" and learned_path is not None:
        raise ULocError(f"learned= is a prior of method=go, not of method={method}")
    ref = go_cfg.learned_sigma_ref
    if ref is not None and learned_path is None:
        raise ULocError("go.learned_sigma_ref weighs the learned prior: it needs learned=<predictions.csv>")
    learned_frame = None if learned_path is None else Estimates.read_frame(learned_path, "learned")
    g = geometry(cfg, go_cfg, method)
    dm, site, anchors, scale, offset, to_label = g.dm, g.site, g.anchors, g.scale, g.offset, g.to_label
    ground, model, place, go_cfg, extra = g.ground, g.model, g.place, g.go_cfg, g.extra
    split = dm.splits["test"]
    seqs = {s.name: s for s in dm.load_sequences("test")}
    ends = split.starts + dm.seq_len - 1
    learned_rows = sigma_rows = None
    if learned_frame is not None:  # the learner's estimate at each window's last row (NaN elsewhere)
        learned_est = Estimates.from_frame(learned_frame, dm, f"learned={learned_path}")
        learned_rows = np.full((len(split.t), dm.num_tags, 3), np.nan)
        learned_rows[ends] = in_space(learned_est.pred.reshape(len(ends), dm.num_tags, dm.pos_dim))
        if which == "surveyed":  # into the anchors' frame
            learned_rows = dm.label_to_g(site)(learned_rows)
        if ref is not None:  # the head's sigma is the same in every rigid frame
            if learned_est.var is None:
                raise ULocError(f"learned={learned_path}: go.learned_sigma_ref needs the learner's std columns "
                                "(a model.head=gaussian run)")
            std = np.full((len(split.t), dm.num_tags, 3), np.nan)
            head = np.sqrt(learned_est.var).reshape(len(ends), dm.num_tags, dm.pos_dim)
            std[ends] = head if dm.pos_dim == 3 else np.concatenate([head, head.mean(-1, keepdims=True)], -1)
            sigma_rows = learned_sigma_from_head(std, go_cfg)
    pred = np.zeros((len(split.t), dm.num_tags * dm.pos_dim))
    jobs = {}
    rows = {name: split.row_seq == i for i, name in enumerate(split.names)}  # each sequence's rows
    for name in split.names:
        seq = seqs[name]
        ranges, rel_sigma = seq.ranges[:, list(dm.tag_index)], None
        if model is not None:  # sigmas relative to ranging.sigma_typical
            ranges, rel_sigma = model.apply(ranges, _power(seq, dm, "test data"))
        problem = GOProblem(seq.t, ranges, anchors, scale, offset, rel_sigma,
                            None if learned_rows is None else learned_rows[rows[name]],
                            None if sigma_rows is None else sigma_rows[rows[name]], ground)
        jobs[name] = Job(method, problem, go_cfg if method == "go" else None, name,
                         place if method == "go" else None)
    procs = min(n_jobs, len(jobs)) if method == "go" else 1  # multilateration: seconds, not worth a process
    t0 = time.perf_counter()
    counts: dict[str, tuple[int, int]] = {}
    estimates = estimate_all(jobs, procs, counts)  # with a place model, each job solves twice (Job.place)
    if place is not None and method == "go":
        found, total = (sum(c[i] for c in counts.values()) for i in (0, 1))
        share = found / max(total, 1)
        print(f"[uloc] place sigmas for {found:,} of {total:,} test ranges ({100 * share:.0f} %) in the second solve",
              flush=True)
        extra["baseline/place_share"] = share
    elapsed = time.perf_counter() - t0
    for name in split.names:
        pred[rows[name]] = to_label(estimates[name])[..., :dm.pos_dim].reshape(len(seqs[name]), -1)  # planar: x, y
    print(f"[uloc] {method} ({which} anchors): {elapsed:.1f} s for {len(split.t):,} steps"
          + (f" ({procs} processes)" if procs > 1 else ""), flush=True)

    name = method if ranging is None else f"{method}_{ranging}"  # e.g. go_power
    if place is not None:
        name += "_place"
    if learned_frame is not None:  # a hybrid: tagged apart from plain GO, e.g. go+mamba
        name = f"{name}+{reporting.run_name(str(learned_path), cfg.get('learned_name'), 'model.name')}"
    tags = tracking.run_tags(cfg, dm, name)
    tags["anchors"] = which
    tags["ranging"] = str(ranging)
    if place is not None:
        tags["place_cell"] = f"{place.cell:g}"
    extra["baseline/seconds"] = elapsed
    est = Estimates.of_split(name, dm, pred[ends], ends)
    metrics = reporting.finish_run(cfg, est, dm, tags, extra)
    return metrics, {"datamodule": dm, "estimates": est}
