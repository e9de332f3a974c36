"""``baseline``: the classical baselines scored like the learned models.

    python -m uloc baseline method=go data=mcd [anchors=surveyed|calibrated]
    python -m uloc baseline method=multilateration data=mcd
    python -m uloc baseline method=go data=mcd learned=<fit run>/predictions.csv

With ``learned=``, GO is a hybrid: at the steps at which no tag hears more than
``go.learned_max_anchors`` anchors, each tag's position is also tied to the learned model's
estimate for the window ending at that step (its causal output), so that through an outage the
learner supplies what the ranges leave open; where the ranges fix the position GO stays pure
geometry (``GOConfig``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import fields, replace

import numpy as np
from tqdm import tqdm

from uloc.baselines.calibration import calibrate_anchors
from uloc.baselines.geometry import interpolate_gaps, multilaterate
from uloc.baselines.go import GOConfig, GroundMap, graph_optimize
from uloc.errors import ULocError
from uloc.tasks import common

log = logging.getLogger("uloc")
METHODS = ("go", "multilateration")
ANCHORS = ("surveyed", "calibrated")


def _start(seq_t, ranges, anchors, scale, offset, go_cfg):
    """GO's start (T, tags, 3): per-step multilateration, its gaps filled by ``go.init_gaps``
    (go_cfg None: held, the multilateration baseline)."""
    solved = [multilaterate(ranges[:, k], anchors, scale, offset) for k in range(ranges.shape[1])]
    if go_cfg is not None and go_cfg.init_gaps == "interpolate":
        return np.stack([interpolate_gaps(seq_t, p, ok) for p, ok in solved], axis=1)
    return np.stack([p for p, _ in solved], axis=1)


def _estimate(method, seq_t, ranges, anchors, scale, offset, go_cfg, desc, ground=None, learned=None):
    """Tag positions (T, tags, 3) in the anchors' frame."""
    init = _start(seq_t, ranges, anchors, scale, offset, go_cfg if method == "go" else None)
    if method == "multilateration":
        return init
    alternatives = None
    if go_cfg.map_start is not None:  # the starts without each anchor heard (GOConfig.map_start)
        alternatives = []
        for a in np.flatnonzero((ranges > 0).any(axis=(0, 1))):
            without = ranges.copy()
            without[..., a] = 0.0
            alternatives.append(_start(seq_t, without, anchors, scale, offset, go_cfg))
    bar = tqdm(total=None, desc=desc, unit="window", leave=False)

    def progress(i, n):
        bar.total = n
        bar.update(1)

    try:
        return graph_optimize(seq_t, ranges, anchors, init, scale, offset, go_cfg, progress, ground, alternatives,
                              learned)
    finally:
        bar.close()


def baseline(cfg):
    common.quiet_known_warnings()
    method, which = str(cfg.method), str(cfg.anchors)
    if method not in METHODS:
        raise ULocError(f"method={method}: choose from {', '.join(METHODS)}")
    if which not in ANCHORS:
        raise ULocError(f"anchors={which}: choose from {', '.join(ANCHORS)}")
    go_cfg = GOConfig(**{f.name: cfg.go[f.name] for f in fields(GOConfig) if f.name in cfg.go})
    if method == "go" and go_cfg.init_gaps not in ("hold", "interpolate"):
        raise ULocError(f"go.init_gaps={go_cfg.init_gaps}: choose hold or interpolate")
    if method == "go" and go_cfg.map_start is not None and go_cfg.outlier_gate is None:
        raise ULocError("go.map_start needs go.outlier_gate (its gated cost compares the starts): set a gate "
                        "or go.map_start=null")
    learned_path = cfg.get("learned")
    if learned_path is None:  # go.sigma_learned has a default; the prior acts only with learned=
        go_cfg = replace(go_cfg, sigma_learned=None)
    elif method == "go" and go_cfg.sigma_learned is None:
        raise ULocError("learned= needs go.sigma_learned=<m> (the learned prior's sigma), not null")
    if method != "go" and learned_path is not None:
        raise ULocError(f"learned= is a prior of method=go, not of method={method}")
    learned_frame = None if learned_path is None else common.read_predictions(str(learned_path), "learned")
    dm = common.build_datamodule(cfg.data)
    if not hasattr(dm, "site"):
        raise ULocError(f"data={dm.name}: the baselines need a site file with anchors (MCD-layout data)")
    dm.set_scaler({"x_min": np.zeros(1), "x_span": np.ones(1), "y_min": np.zeros(1), "y_span": np.ones(1)})
    dm.setup("test")
    site = dm.site()
    if site is None:
        raise ULocError(f"data={dm.name}: no site.yaml next to the label folders of {dm.root}")
    label_in_l = getattr(dm, "label_source", "gndtruth") == "slamprior"
    extra: dict[str, float] = {}
    needs_ground = method == "go" and (go_cfg.sigma_height is not None or go_cfg.map_start is not None)
    needs_train = which == "calibrated" or needs_ground
    train = dm.drop_holdout(dm.load_sequences("train")) if needs_train else []
    if needs_train and not train:
        raise ULocError(f"{'anchors=calibrated' if which == 'calibrated' else 'go.sigma_height / go.map_start'} needs "
                        "training sequences (data.train)")
    train_pos = np.concatenate([s.pos[:, list(dm.tag_index)] for s in train]) if train else None
    if which == "surveyed":
        anchors, scale, offset = site.anchors, None, None  # frame G
        to_label = site.to_l if label_in_l else (lambda p: p)
    else:
        rng = np.concatenate([s.ranges[:, list(dm.tag_index)] for s in train])
        cal = calibrate_anchors(train_pos, rng, f_scale=float(cfg.calibration.f_scale),
                                fit_scale=bool(cfg.calibration.fit_scale))
        anchors, scale, offset = cal.anchors, cal.scale, cal.offset  # the labels' frame
        to_label = lambda p: p  # noqa: E731
        in_g = dm.label_to_g(site)(cal.anchors)
        err = np.linalg.norm(in_g - site.anchors, axis=1)
        print("[uloc] calibrated anchors (error to the surveyed positions, frame G):")
        print(f"{'anchor':>6} {'ranges':>8} {'error m':>8} {'scale':>7} {'offset m':>9} {'rms m':>7}")
        for a in range(len(err)):
            print(f"{a:>6} {cal.n_ranges[a]:>8} {err[a]:>8.2f} {cal.scale[a]:>7.3f} {cal.offset[a]:>9.2f} {cal.rms_residual[a]:>7.2f}")
            if np.isfinite(err[a]):
                extra[f"calib/anchor_error/{a}"] = float(err[a])
        if np.isfinite(err).any():
            extra["calib/anchor_error_median"] = float(np.nanmedian(err))
        if np.isnan(anchors).any():
            bad = [str(a) for a in np.flatnonzero(np.isnan(anchors[:, 0]))]
            raise ULocError(f"anchors=calibrated: anchors {', '.join(bad)} have too few training ranges to calibrate")

    ground = None
    if needs_ground:
        # the prior map's terrain in the anchors' frame (G for surveyed anchors)
        ground = GroundMap(dm.label_to_g(site)(train_pos.reshape(-1, 3)) if which == "surveyed" else train_pos)
    split = dm.splits["test"]
    seqs = {s.name: s for s in dm.load_sequences("test")}
    ends = split.starts + dm.seq_len - 1
    learned_rows = None
    if learned_frame is not None:  # the learner's estimate at each window's last row (NaN elsewhere)
        common.check_test_windows(learned_frame, dm, "learned", learned_path)
        if dm.pos_dim != 3:
            raise ULocError(f"learned={learned_path}: the GO prior needs 3-D positions (data pos_dim {dm.pos_dim})")
        learned_rows = np.full((len(split.t), dm.num_tags, 3), np.nan)
        learned_rows[ends] = common.read_positions(learned_frame, dm, "pred").reshape(len(ends), dm.num_tags, 3)
        if which == "surveyed":  # into the anchors' frame
            learned_rows = dm.label_to_g(site)(learned_rows)
    pred = np.zeros((len(split.t), dm.num_tags * 3))
    t0 = time.perf_counter()
    for i, name in enumerate(split.names):
        seq = seqs[name]
        rows = split.row_seq == i
        est = _estimate(method, seq.t, seq.ranges[:, list(dm.tag_index)], anchors, scale, offset, go_cfg, name,
                        ground, None if learned_rows is None else learned_rows[rows])
        pred[rows] = to_label(est).reshape(len(seq), -1)
    elapsed = time.perf_counter() - t0
    print(f"[uloc] {method} ({which} anchors): {elapsed:.1f} s for {len(split.t):,} steps", flush=True)

    predictions = {"seq": split.seq_ids, "end": ends, "pred": pred[ends], "target": split.y[ends]}
    name = method
    if learned_frame is not None:  # a hybrid: tagged apart from plain GO, e.g. go+mamba
        name = f"{method}+{common.run_name(str(learned_path), cfg.get('learned_name'), 'model.name')}"
    tags = common.run_tags(cfg, dm, name)
    tags["anchors"] = which
    extra["baseline/seconds"] = elapsed
    metrics = common.finish_estimates(cfg, dm, predictions, name, tags, extra)
    return metrics, {"datamodule": dm, "predictions": predictions}
